"""``make("family/name", **kwargs)``: the one way to build an env of this package."""
from __future__ import annotations

import gymnasium as gym

# Families and what their names look like; the env classes check the name itself.
_FAMILIES = {
    "dmc": "dmc/<domain>-<task>, e.g. dmc/cartpole-swingup, dmc/walker-walk",
    "atari": "atari/<game>, e.g. atari/pong, atari/ms_pacman",
}


def make(env_id: str, **kwargs) -> gym.Env:
    family, sep, name = env_id.partition("/")
    if not sep or family not in _FAMILIES or not name:
        raise ValueError(
            f"unknown env id {env_id!r}; expected one of: " + "; ".join(_FAMILIES.values())
        )
    if family == "dmc":
        from reswm_envs.dmc import DMCEnv

        domain, dash, task = name.partition("-")
        if not dash:
            raise ValueError(f"dmc ids are dmc/<domain>-<task>, got {env_id!r}")
        return DMCEnv(domain, task.replace("-", "_"), **kwargs)
    from reswm_envs.atari import AtariEnv

    return AtariEnv(name, **kwargs)


def names() -> list[str]:
    """Examples of valid ids, one per family."""
    return ["dmc/cartpole-swingup", "atari/pong"]
