"""Learning curve: train one agent on one env, evaluate it every N steps, write
the results to a folder and print them as a table.

    python -m reswm_client.curve --env dmc/cartpole-swingup --env-arg obs_type=state \\
        --preset cpu --steps 20000 --eval-every 2000 --out runs/curve-cartpole

It starts and stops its own server. Training env steps wait (client-side) while the
trainer is behind its train ratio, so the ratio in the config is the ratio the run
holds; the server itself never makes an Act wait for training.

Writes into --out: metrics.jsonl (one line per train episode and per evaluation),
summary.json, server.log and the server's checkpoints (ckpt/).
"""
from __future__ import annotations

import argparse
import json
import pathlib
import time

import numpy as np

from reswm_client.__main__ import _env_kwargs
from reswm_client.client import AgentClient
from reswm_client.runner import make_env
from reswm_client.server import LocalServer


def random_returns(env, episodes: int, seed: int) -> list[float]:
    """Returns of the uniform random policy: the floor a learning curve must rise above."""
    env.action_space.seed(seed)
    out = []
    for i in range(episodes):
        env.reset(seed=seed + 1000 + i)
        ret, done = 0.0, False
        while not done:
            _, r, term, trunc, _ = env.step(env.action_space.sample())
            ret += r
            done = term or trunc
        out.append(ret)
    return out


def evaluate(client: AgentClient, env, episodes: int, seed: int) -> list[float]:
    agent = client.open_session(env.observation_space, env.action_space, eval=True)
    out = []
    for i in range(episodes):
        obs, _ = env.reset(seed=seed + i)
        ret, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = env.step(agent.act(obs))
            agent.observe(obs, r, term, trunc)
            ret += r
            done = term or trunc
        out.append(ret)
    agent.close()
    return out


def wait_for_trainer(client: AgentClient, slack: float = 0.9, timeout: float = 600.0) -> float:
    """Blocks while the trainer is behind the configured ratio; returns seconds waited."""
    start = time.monotonic()
    while time.monotonic() - start < timeout:
        s = client.status()
        behind = (
            s.steps_ingested > s.prefill_steps
            and s.target_train_ratio > 0
            and s.gradient_steps > 0
            and s.train_ratio < slack * s.target_train_ratio * (1 - s.prefill_steps / max(s.steps_ingested, 1))
        )
        if not behind:
            break
        time.sleep(0.05)
    return time.monotonic() - start


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.curve", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--env", default="dmc/cartpole-swingup")
    p.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="server config override")
    p.add_argument("--steps", type=int, default=20000, help="agent steps of training")
    p.add_argument("--eval-every", type=int, default=2000)
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--random-episodes", type=int, default=5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", required=True)
    args = p.parse_args(argv)

    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    env_kwargs = _env_kwargs(args.env_arg)
    env = make_env(args.env, **env_kwargs)
    eval_env = make_env(args.env, **env_kwargs)
    repeat = getattr(env, "action_repeat", 1)
    metrics = open(out / "metrics.jsonl", "w")

    def log(record: dict) -> None:
        metrics.write(json.dumps(record) + "\n")
        metrics.flush()

    rand = random_returns(eval_env, args.random_episodes, args.seed)
    log({"type": "random", "returns": rand, "mean": float(np.mean(rand))})
    print(f"random policy: {np.mean(rand):.1f} ± {np.std(rand):.1f} over {len(rand)} episodes", flush=True)

    server_args = ["--seed", str(args.seed), "--checkpoint-dir", str(out / "ckpt")]
    for s in args.set:
        server_args += ["--set", s]
    rows = []
    with LocalServer(preset=args.preset, args=tuple(server_args), log_path=out / "server.log") as server, \
            AgentClient(server.address) as client:
        start = time.monotonic()
        waited = 0.0
        agent = client.open_session(env.observation_space, env.action_space)
        obs, _ = env.reset(seed=args.seed)
        ret, steps, next_eval = 0.0, 0, 0
        while True:
            if steps >= next_eval:
                returns = evaluate(client, eval_env, args.eval_episodes, seed=10_000 + steps)
                s = client.status()
                row = {
                    "type": "eval",
                    "agent_steps": steps,
                    "env_steps": steps * repeat,
                    "wall_s": round(time.monotonic() - start, 1),
                    "return_mean": float(np.mean(returns)),
                    "return_std": float(np.std(returns)),
                    "returns": returns,
                    "gradient_steps": s.gradient_steps,
                    "model_version": s.model_version,
                    "train_ratio": s.train_ratio,
                    "waited_s": round(waited, 1),
                    "losses": dict(s.losses),
                }
                log(row)
                rows.append(row)
                print(f"step {steps:>7} | env {steps * repeat:>7} | {row['wall_s'] / 60:6.1f} min | eval "
                      f"{row['return_mean']:7.1f} ± {row['return_std']:5.1f} | grad steps {s.gradient_steps:>6} "
                      f"| ratio {s.train_ratio:6.1f}", flush=True)
                next_eval += args.eval_every
                if steps >= args.steps:
                    break
            action = agent.act(obs)
            obs, r, term, trunc, _ = env.step(action)
            agent.observe(obs, r, term, trunc)
            ret += r
            steps += 1
            if term or trunc:
                log({"type": "train", "agent_steps": steps, "return": ret,
                     "wall_s": round(time.monotonic() - start, 1)})
                ret = 0.0
                obs, _ = env.reset()
                waited += wait_for_trainer(client)
        agent.close()
        final = client.status()
        seconds = time.monotonic() - start

    summary = {
        "env": args.env, "env_args": env_kwargs, "preset": args.preset, "overrides": args.set,
        "seed": args.seed, "agent_steps": args.steps, "env_steps": args.steps * repeat,
        "wall_s": round(seconds, 1), "gradient_steps": final.gradient_steps,
        "gradient_steps_per_s": final.gradient_steps / seconds, "random_mean": float(np.mean(rand)),
        "final_eval_mean": rows[-1]["return_mean"], "best_eval_mean": max(r["return_mean"] for r in rows),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print("\n| agent steps | env steps | wall-clock (min) | eval return (mean ± std) | gradient steps |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(f"| {r['agent_steps']} | {r['env_steps']} | {r['wall_s'] / 60:.1f} | "
              f"{r['return_mean']:.1f} ± {r['return_std']:.1f} | {r['gradient_steps']} |")
    print(f"\nrandom policy: {np.mean(rand):.1f}; results in {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
