"""Evaluates a run's checkpoint again: more episodes than the run's own evaluations, and
the policy's sampled actions beside its greedy ones, paired episode by episode.

    python -m reswm_client.evaluate RUN_FOLDER [--checkpoint ckpt-N] [--episodes 20]
        [--modes greedy,sampled] [--seed 20000] [--out FILE.json]

A server with the run's agent, variant and overrides loads a copy of the checkpoint (the
run's own ``ckpt/`` is only read, so a run that is going on can be evaluated) and never
trains. ``greedy`` episodes are eval sessions, as the run's evaluations are (the policy's
mean, nothing stored); ``sampled`` ones a training session, the actions the run's training
episodes took, whose transitions go to the copy and are dropped with it. Every mode plays
the same env seeds, so episode i of one starts where episode i of another does.
"""
from __future__ import annotations

import argparse
import json
import pathlib
import shutil
import statistics
import sys
import tempfile

from reswm_client.client import AgentClient
from reswm_client.experiment import RunSpec, _recorded, evaluate, server_args
from reswm_client.server import LocalServer
from reswm_envs import make_env

MODES = ("greedy", "sampled")
# Never reached: the server acts and stores, and its trainer waits for this much replay.
NO_TRAINING = 10**12


def newest(ckpt: pathlib.Path) -> str:
    """The checkpoint ``ckpt/latest`` names."""
    try:
        return (ckpt / "latest").read_text().strip()
    except OSError:
        raise ValueError(f"{ckpt} holds no checkpoint (results/ keeps none)") from None


def copy_checkpoint(ckpt: pathlib.Path, checkpoint: str, dest: pathlib.Path, named: bool, tries: int = 3) -> str:
    """Copies ``checkpoint`` to ``dest`` as its only (latest) one; returns the name copied.
    A running run prunes old checkpoints as it writes new ones, so a copy can lose its
    source midway: the newest is then copied again, unless the caller named this one."""
    for _ in range(tries):
        try:
            shutil.copytree(ckpt / checkpoint, dest / checkpoint)
            (dest / "latest").write_text(checkpoint)
            return checkpoint
        except (FileNotFoundError, shutil.Error):
            if named:
                raise ValueError(f"{ckpt / checkpoint} was pruned by its run while being copied; "
                                 f"name a newer one") from None
            shutil.rmtree(dest, ignore_errors=True)
            checkpoint = newest(ckpt)
    raise ValueError(f"{ckpt}: its newest checkpoint was pruned during each of {tries} copies")


def evaluate_checkpoint(run: pathlib.Path, checkpoint: str | None = None, episodes: int = 20,
                        modes: tuple[str, ...] = MODES, seed: int = 20_000, threads: int = 1) -> dict:
    """Episodes of the run's policy at ``checkpoint`` (default: its newest), per mode: one
    record each (return, length, control metrics, the actions a_t)."""
    recorded = _recorded(run)
    if recorded is None:
        raise ValueError(f"{run} is not a run folder (no run.json)")
    spec = RunSpec(**recorded)
    unknown = set(modes) - set(MODES)
    if unknown:
        raise ValueError(f"unknown modes {sorted(unknown)}; choose from {list(MODES)}")
    named = checkpoint is not None
    checkpoint = checkpoint or newest(run / "ckpt")
    if not (run / "ckpt" / checkpoint / "meta.toml").exists():
        raise ValueError(f"{run / 'ckpt' / checkpoint} is not a checkpoint")
    env_args = {k: tuple(v) if isinstance(v, list) else v for k, v in spec.env_args.items()}
    env = make_env(spec.env, **env_args)
    try:
        with tempfile.TemporaryDirectory(prefix="reswm-evaluate-") as tmp:
            ckpt = pathlib.Path(tmp) / "ckpt"
            checkpoint = copy_checkpoint(run / "ckpt", checkpoint, ckpt, named)
            # After the run's overrides, so that it wins over their prefill.
            args = [*server_args(spec, ckpt, threads), "--set", f"train.prefill_steps={NO_TRAINING}"]
            with LocalServer(preset=spec.preset, args=tuple(args), log_path=pathlib.Path(tmp) / "server.log") \
                    as server, AgentClient(server.address) as client:
                status = client.status()
                out = {"run": str(run), "checkpoint": checkpoint, "gradient_steps": status.gradient_steps,
                       "seed": seed, "modes": {}}
                for mode in modes:
                    out["modes"][mode] = evaluate(client, env, episodes, seed, sampled=mode == "sampled")
                if client.status().gradient_steps != status.gradient_steps:
                    raise RuntimeError("the server trained during the evaluation")
    finally:
        env.close()
    return out


def table(result: dict) -> str:
    rows = ["| mode | episodes | return mean ± std | min | max | mean abs change | energy |",
            "|---|---|---|---|---|---|---|"]
    for mode, records in result["modes"].items():
        r = [e["return"] for e in records]
        change = statistics.fmean(e["mean_abs_change"] for e in records)
        energy = statistics.fmean(e["energy"] for e in records)
        rows.append(f"| {mode} | {len(r)} | {statistics.fmean(r):.1f} ± {statistics.pstdev(r):.1f} | {min(r):.1f} "
                    f"| {max(r):.1f} | {change:.3f} | {energy:.1f} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.evaluate", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("run", type=pathlib.Path, help="a run folder (with run.json and ckpt/)")
    p.add_argument("--checkpoint", help="which ckpt-N in its ckpt/ (default: the newest)")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--modes", default=",".join(MODES), help="greedy, sampled or both")
    p.add_argument("--seed", type=int, default=20_000, help="env seed of the first episode")
    p.add_argument("--threads", type=int, default=1, help="the server's torch threads")
    p.add_argument("--out", type=pathlib.Path, help="write every episode (returns, metrics, actions) here")
    args = p.parse_args(argv)
    try:
        result = evaluate_checkpoint(args.run, args.checkpoint, args.episodes, tuple(args.modes.split(",")),
                                     args.seed, args.threads)
    except ValueError as e:
        print(f"evaluate: {e}", file=sys.stderr)
        return 2
    print(f"{result['run']} at {result['checkpoint']} ({result['gradient_steps']} updates), "
          f"env seeds {args.seed}..{args.seed + args.episodes - 1}")
    print(table(result))
    for mode, records in result["modes"].items():
        print(f"{mode} returns: {[round(e['return'], 1) for e in records]}")
    if args.out:
        for records in result["modes"].values():
            for e in records:
                e["actions"] = e["actions"].tolist()
        args.out.write_text(json.dumps(result, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
