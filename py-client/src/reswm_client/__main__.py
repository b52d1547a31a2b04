"""``python -m reswm_client``: run an env against the agent server, or ask its status."""
from __future__ import annotations

import argparse
import sys

from reswm_client.client import AgentClient
from reswm_client.runner import env_kwargs, run
from reswm_client.vector import MODES, default_mode, make_vector_env
from reswm_envs import make_env


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m reswm_client", description=__doc__)
    parser.add_argument("--server", default="127.0.0.1:50051", help="agent-server address")
    sub = parser.add_subparsers(dest="command", required=True)

    p_run = sub.add_parser("run", help="drive an env against the server")
    p_run.add_argument("--env", default="dmc/cartpole-swingup", help="dmc/<domain>-<task>, atari/<game> or a gymnasium id")
    p_run.add_argument("--steps", type=int, default=5000, help="agent steps (each repeats the action per the env)")
    p_run.add_argument("--seed", type=int, default=0)
    p_run.add_argument("--eval", action="store_true", help="deterministic actions, nothing stored")
    p_run.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE",
                       help="keyword argument for the env, e.g. action_repeat=4 or obs_type=state")
    p_run.add_argument("--envs", type=int, default=1, help="envs stepped from this process, one session each, "
                       "with one Act and one Observe call per step for all")
    p_run.add_argument("--vector", choices=MODES, default=None,
                       help="with --envs > 1: async (a subprocess per env) or sync; default async for pixels, "
                            "sync for vector observations")
    p_run.add_argument("--no-progress", action="store_true")

    sub.add_parser("status", help="print the server's status")
    args = parser.parse_args(argv)

    with AgentClient(args.server) as client:
        try:
            client.wait_ready(timeout=10)
        except Exception:
            print(f"no agent-server answers at {args.server}", file=sys.stderr)
            return 2
        if args.command == "status":
            print(client.status())
            return 0
        kwargs = env_kwargs(args.env_arg)
        if args.envs > 1:
            env = make_vector_env(args.env, args.envs, kwargs, args.vector or default_mode(args.env, kwargs))
        else:
            env = make_env(args.env, **kwargs)
        summary = run(env, client, args.steps, seed=args.seed, eval=args.eval, progress=not args.no_progress)
        env.close()
        status = client.status()
        print(f"summary: {summary}")
        print(f"server: {status.steps_ingested} steps ingested, {status.gradient_steps} gradient steps, "
              f"model version {status.model_version}, train ratio {status.train_ratio:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
