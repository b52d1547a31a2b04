"""``make("family/name", **kwargs)``: the one way to build an env of this package;
``make_env`` takes any id, passing those of other families to ``gymnasium.make``."""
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


def make_env(env_id: str, **kwargs) -> gym.Env:
    """``dmc/...`` and ``atari/...`` from this package, any other id from gymnasium."""
    if env_id.split("/", 1)[0] in _FAMILIES:
        return make(env_id, **kwargs)
    return gym.make(env_id, **kwargs)
