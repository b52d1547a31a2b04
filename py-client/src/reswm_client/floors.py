"""Scripted floors for a discrete-action env: the uniform random policy and each constant
action, on the env seeds a run's random baseline plays (``experiment.floor_seeds``).

    python -m reswm_client.floors atari/assault [--episodes 5] [--seed 0] [--out FILE.json]

A learned policy that sits on one action scores what that action scores alone; a
learning curve has to rise above the best of these rows, not only above random.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import statistics
import sys
import time

from gymnasium import error, spaces

from reswm_client.driver import ConstantAgent, RandomAgent, play
from reswm_client.experiment import floor_seeds
from reswm_envs import make_env


def action_names(env) -> list[str]:
    """The env's names for its actions (ALE's meanings), else their indices."""
    meanings = getattr(env.unwrapped, "get_action_meanings", None)
    n = env.action_space.n
    names = list(meanings()) if meanings is not None else []
    return names if len(names) == n else [str(i) for i in range(n)]


def floors(env, episodes: int, seed: int) -> list[dict]:
    """One row per policy: random first, then each constant action, every one on the same seeds."""
    if not isinstance(env.action_space, spaces.Discrete):
        raise ValueError(f"constant floors need a discrete action space, not {env.action_space}")
    seeds = floor_seeds(episodes, seed)
    policies = [("random", None, RandomAgent(env.action_space, seed))]
    policies += [(f"always {name}", a, ConstantAgent(a)) for a, name in enumerate(action_names(env))]
    rows = []
    for policy, action, agent in policies:
        start = time.monotonic()
        played = play(env, agent, seeds)
        returns = [ep.ret for ep in played]
        rows.append({"policy": policy, "action": action, "mean": statistics.fmean(returns), "returns": returns,
                     "lengths": [ep.length for ep in played], "seconds": round(time.monotonic() - start, 1)})
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| policy | mean return | returns | episode lengths |", "|---|---:|---|---|"]
    for r in rows:
        rets = ", ".join(f"{x:g}" for x in r["returns"])
        lines.append(f"| {r['policy']} | {r['mean']:.1f} | {rets} | {', '.join(map(str, r['lengths']))} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.floors", description=__doc__.split("\n\n")[0])
    p.add_argument("env", help="an env id, as experiment's --env (atari/assault)")
    p.add_argument("--episodes", type=int, default=5, help="per policy (a run's random baseline plays 5)")
    p.add_argument("--seed", type=int, default=0, help="a run's --seeds value: the same env seeds as its baseline")
    p.add_argument("--out", type=pathlib.Path, help="also write the rows as JSON")
    args = p.parse_args(argv)
    try:  # an unknown id or a continuous env: one line, not a traceback
        env = make_env(args.env)
        try:
            rows = floors(env, args.episodes, args.seed)
        finally:
            env.close()
    except (ValueError, error.Error) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    print(table(rows))
    if args.out:
        args.out.write_text(json.dumps(rows, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
