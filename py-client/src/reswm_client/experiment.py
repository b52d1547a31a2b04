"""Experiments: train and evaluate agents over envs × variants × seeds, one run folder each.

    python -m reswm_client.experiment --name cmp --env dmc/cartpole-swingup --env-arg obs_type=state \\
        --variants full,absolute --seeds 0,1,2 --preset cpu,dmc-proprio --steps 16000 --eval-every 2000

Every run starts and stops its own server. Training env steps wait (client-side, at
episode ends) while the server's limiter says the trainer is behind its train ratio
(``Status.trainer_behind``), so the ratio in the config is the ratio the run holds; the
server itself never makes an Act wait for training.

A run folder, ``<root>/<name>/<env>/<variant>/seed<k>/``, holds run.json (what was asked),
config.toml (the server's resolved config), metrics.jsonl (train episodes; per evaluation:
every episode's return, length and control metrics, and the first episode's action trace),
ckpt/, tb/ (the server's TensorBoard events), openl/ (the world model's open-loop
prediction at each evaluation, a PNG), server.log, and summary.json, written last. A
sweep run again skips every run that has its summary.json and resumes the others (below);
with a larger ``--steps`` it takes finished runs on from their checkpoints. A folder that
holds a run asked differently is never overwritten: the sweep stops and says what differs.

Determinism: env seeds, the server's seed and replay sampling follow ``--seeds``; the
acting and training threads run side by side, so which weights choose an action depends
on timing, and two runs of one seed agree in distribution, not bit for bit.
"""
from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import pathlib
import shutil
import threading
import time
import traceback
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, field

import grpc
import numpy as np
from tqdm import tqdm

from reswm_client import predict as openl
from reswm_client.client import AgentClient
from reswm_client.driver import Driver, Episode, RandomAgent, play
from reswm_client.metrics import control_metrics
from reswm_client.runner import env_kwargs
from reswm_client.server import LocalServer, wait_until_free
from reswm_client.vector import VectorDriver, default_mode, make_vector_env
from reswm_envs import make_env

VARIANTS = ("full", "absolute", "no-odl", "no-reg", "plain")

# Which server defaults a run's overrides are relative to; a run.json without it is of 1.
# 2: `rad` builds RAD's encoder head (no tanh after its LayerNorm) unless a config says.
DEFAULTS = 2


@dataclass
class RunSpec:
    env: str
    env_args: dict
    variant: str
    seed: int
    preset: str
    steps: int
    eval_every: int
    eval_episodes: int
    random_episodes: int = 5
    overrides: list[str] = field(default_factory=list)
    agent: str = "dreamer"
    envs: int = 1  # training envs stepped together (one session each); evaluation uses one
    defaults: int = DEFAULTS

    def folder(self, root: pathlib.Path, name: str) -> pathlib.Path:
        slug = self.env.replace("/", "-") + "".join(f"-{k}={v}" for k, v in sorted(self.env_args.items()))
        who = self.variant if self.agent == "dreamer" else f"{self.agent}-{self.variant}"
        return root / name / slug / who / f"seed{self.seed}"


def random_returns(env, episodes: int, seed: int) -> list[float]:
    """Returns of the uniform random policy: the floor a learning curve must rise above."""
    return [ep.ret for ep in play(env, RandomAgent(env.action_space, seed), floor_seeds(episodes, seed))]


def floor_seeds(episodes: int, seed: int) -> list[int]:
    """The env seeds of a run's random baseline (and of reswm_client.floors)."""
    return [seed + 1000 + i for i in range(episodes)]


def evaluate(client: AgentClient, env, episodes: int, seed: int, sampled: bool = False) -> list[dict]:
    """Deterministic episodes in an eval session (nothing stored), or with ``sampled`` the
    policy's sampled actions in a training session (stored); one record each. Control
    metrics are computed on a_t in the policy's space (one-hot for discrete)."""
    agent = client.open_session(env.observation_space, env.action_space, eval=not sampled)
    driver = Driver(env, agent)
    records, policy_actions = [], []
    driver.on_step(lambda step: policy_actions.append(agent.last.action))

    @driver.on_episode
    def record(ep: Episode) -> None:
        a = np.array(policy_actions)
        records.append({"return": ep.ret, "length": ep.length, **control_metrics(a), "actions": a})
        policy_actions.clear()

    for i in range(episodes):
        driver.reset(seed=seed + i)
        driver(episodes=1)
    agent.close()
    return records


# How long a training env waits at most at an episode's end for the trainer to catch up.
TRAINER_WAIT_S = 600.0


def wait_for_trainer(client: AgentClient, timeout: float = TRAINER_WAIT_S) -> float:
    """Blocks while the server's limiter says the trainer is behind; returns seconds waited."""
    start = time.monotonic()
    while time.monotonic() - start < timeout and client.status().trainer_behind:
        time.sleep(0.05)
    return time.monotonic() - start


def _as_recorded(spec: RunSpec) -> dict:
    """The spec as run.json holds it (tuples come back as lists)."""
    return json.loads(json.dumps(asdict(spec)))


def _recorded(folder: pathlib.Path) -> dict | None:
    """What the run in ``folder`` was asked to do (its run.json), None where there is none,
    in today's defaults: a run asked under older ones gets the overrides that say what it ran."""
    try:
        # (runs written before the agent field were of the world model)
        recorded = {"agent": "dreamer", "envs": 1, "defaults": 1, **json.loads((folder / "run.json").read_text())}
    except (OSError, ValueError, TypeError):  # (TypeError: a run.json that is not an object)
        return None
    if recorded["defaults"] == 1:
        overrides = list(recorded.get("overrides") or [])
        if recorded["agent"] == "rad" and not any(str(o).startswith("sac.head_tanh=") for o in overrides):
            recorded["overrides"] = [*overrides, "sac.head_tanh=true"]
        recorded["defaults"] = 2
    return recorded


def plan(spec: RunSpec, folder: pathlib.Path) -> str:
    """What a sweep does with ``folder``: "new", "done", "resume" (an unfinished run of this
    spec) or "extend" (a run of this spec but for fewer ``--steps``, which goes on from its
    last evaluation and checkpoint). A folder that holds another run is never overwritten:
    ValueError names what differs."""
    recorded = _recorded(folder)
    if recorded is None:
        return "new"
    wanted = _as_recorded(spec)
    differs = sorted(k for k in wanted.keys() | recorded.keys() if wanted.get(k) != recorded.get(k))
    finished = (folder / "summary.json").exists()
    if not differs:
        return "done" if finished else "resume"
    if differs == ["steps"] and recorded["steps"] < spec.steps:
        if not (folder / "ckpt" / "latest").exists():
            raise ValueError(f"{folder} ran to {recorded['steps']} steps and cannot go on to {spec.steps}: "
                             "its checkpoint is not there (results/ keeps no checkpoints)")
        return "extend"
    asked = ", ".join(f"{k} {recorded.get(k)!r} (now {wanted.get(k)!r})" for k in differs)
    raise ValueError(f"{folder} holds another run: {asked}; use another --name or move that folder away")


def _extend(spec: RunSpec, folder: pathlib.Path) -> None:
    """Makes a run of fewer steps an unfinished run of ``spec``: resuming does the rest."""
    (folder / "run.json").write_text(json.dumps(asdict(spec), indent=2))
    (folder / "summary.json").unlink(missing_ok=True)


def _resume_point(spec: RunSpec, folder: pathlib.Path) -> list[dict] | None:
    """The metrics of an unfinished run of this same spec (whole lines, from its random
    baseline on), where it evaluated at least once; None where there is nothing to resume."""
    if _recorded(folder) != _as_recorded(spec):
        return None
    try:
        lines = (folder / "metrics.jsonl").read_text().splitlines()
    except OSError:
        return None
    rows = []
    for line in lines:
        try:
            rows.append(json.loads(line))
        except ValueError:  # a line the stopped run was writing
            break
    has_eval = any(r.get("type") == "eval" for r in rows)
    return rows if has_eval and rows and rows[0].get("type") == "random" else None


class _StateGone(Exception):
    """A run's metrics go further than its server's checkpoint and replay."""


def _cut(rows: list[dict], ingested: int) -> tuple[list[dict], int]:
    """Where a resumed run goes on: at the env steps its server counts (its checkpoint's and
    replay log's), which can be past the last evaluation. The steps after that evaluation
    are in replay and in the train ratio's count, so collecting them again would train the
    run on more steps than it is asked to. Returns the rows up to that point, and it; a
    server that counts fewer steps than the last evaluation (``ckpt/`` gone) cannot go on."""
    last_eval = max(r["agent_steps"] for r in rows if r.get("type") == "eval")
    if ingested < last_eval:
        raise _StateGone(f"its server counts {ingested} env steps, fewer than its last evaluation's "
                         f"{last_eval} (its ckpt/ is gone or was cut short)")
    return [r for r in rows if r.get("agent_steps", 0) <= ingested], ingested


def run_one(spec: RunSpec, folder: pathlib.Path, progress=print, bar: bool = False,
            threads: int | None = None) -> dict:
    """Trains and evaluates one agent; writes its folder; returns its summary. A run that
    stopped part-way (preempted, killed) goes on where its server's checkpoint and replay
    log in ``ckpt/`` leave it (``_cut``), and metrics.jsonl goes on; one whose ``ckpt/``
    no longer holds what its metrics say is run again from zero, not mixed with a new model.
    ``bar``: a progress bar over the run's agent steps (the progress lines print above it).
    ``threads``: the trainer's libtorch threads (``train.threads``), a setting of the machine,
    not of the run: it is not in run.json, so a run may go on with another."""
    try:
        return _run(spec, folder, progress, bar, _resume_point(spec, folder), threads)
    except _StateGone as gone:
        progress(f"{spec.variant:>8} seed {spec.seed} | {gone}: starting it again from zero")
        return _run(spec, folder, progress, bar, None, threads)


def server_args(spec: RunSpec, ckpt: pathlib.Path, threads: int | None, sets: tuple[str, ...] = ()) -> list[str]:
    """The agent-server flags that build ``spec``'s agent on the checkpoints in ``ckpt``:
    ``sets``, then the threads, then the run's own overrides, each a ``--set``."""
    args = ["--seed", str(spec.seed), "--agent", spec.agent, "--variant", spec.variant, "--checkpoint-dir", str(ckpt)]
    for s in [*sets, *([f"train.threads={threads}"] if threads else []), *spec.overrides]:
        args += ["--set", s]
    return args


def _run(spec: RunSpec, folder: pathlib.Path, progress, bar: bool, kept: list[dict] | None,
         threads: int | None) -> dict:
    if kept is None:
        if folder.exists():
            wait_until_free(folder / "ckpt")
            shutil.rmtree(folder)
        folder.mkdir(parents=True)
        (folder / "run.json").write_text(json.dumps(asdict(spec), indent=2))
    env = make_env(spec.env, **spec.env_args)
    eval_env = make_env(spec.env, **spec.env_args)
    try:
        return _train(spec, folder, progress, bar, kept, threads, env, eval_env)
    finally:  # a sweep makes two per run: renderers and emulators must not pile up
        env.close()
        eval_env.close()


def _train(spec: RunSpec, folder: pathlib.Path, progress, bar: bool, kept: list[dict] | None,
           threads: int | None, env, eval_env) -> dict:
    repeat = getattr(env, "action_repeat", 1)
    # The runner's own session waits for the trainer: the server must not reclaim it meanwhile.
    args = ["--logdir", str(folder / "tb"),
            *server_args(spec, folder / "ckpt", threads, (f"act.session_idle_s={int(3 * TRAINER_WAIT_S)}",))]
    with LocalServer(preset=spec.preset, args=tuple(args), log_path=folder / "server.log") as server, \
            AgentClient(server.address) as client:
        status = client.status()
        if kept is not None:
            kept, base = _cut(kept, status.steps_ingested)
        (folder / "config.toml").write_text(status.config_toml)
        metrics = open(folder / "metrics.jsonl", "w")

        def log(record: dict) -> None:
            metrics.write(json.dumps(record) + "\n")
            metrics.flush()

        waited = 0.0
        if kept is None:
            base = 0
            rand = random_returns(eval_env, spec.random_episodes, spec.seed)
            log({"type": "random", "returns": rand, "mean": float(np.mean(rand))})
            start = time.monotonic()
        else:
            for row in kept:
                log(row)
            rand = kept[0]["returns"]
            # The run's clock and waiting as its last kept row has them.
            start = time.monotonic() - next(r["wall_s"] for r in reversed(kept) if "wall_s" in r)
            waited = next((r["waited_s"] for r in reversed(kept) if "waited_s" in r), 0.0)
            progress(f"{spec.variant:>8} seed {spec.seed} | resuming at step {base}")
            log({"type": "resume", "agent_steps": base, "env_steps": base * repeat,
                 "wall_s": round(time.monotonic() - start, 1)})
        evals = [r for r in (kept or []) if r["type"] == "eval"]
        if spec.envs > 1:
            train_envs = make_vector_env(spec.env, spec.envs, spec.env_args, default_mode(spec.env, spec.env_args))
            driver = VectorDriver(train_envs, client)
        else:
            driver = Driver(env, client.open_session(env.observation_space, env.action_space))

        @driver.on_episode
        def train_episode(ep: Episode) -> None:
            nonlocal waited
            waited += wait_for_trainer(client)
            log({"type": "train", "agent_steps": base + driver.steps, "return": ep.ret,
                 "wall_s": round(time.monotonic() - start, 1), "waited_s": round(waited, 1)})

        meter = tqdm(total=spec.steps, initial=base, unit="step", dynamic_ncols=True, disable=not bar)
        if bar:
            progress = meter.write

            @driver.on_step
            def count(step) -> None:
                meter.update(step.n)

        driver.reset(seed=spec.seed + base)
        # The first evaluation due: at 0, or the first multiple of eval_every a resumed run has not logged.
        next_eval = -(-base // spec.eval_every) * spec.eval_every
        while True:
            steps = base + driver.steps
            due = steps >= next_eval or steps >= spec.steps
            if due and not (evals and evals[-1]["agent_steps"] == steps):  # else logged before a stop
                episodes = evaluate(client, eval_env, spec.eval_episodes, seed=10_000 + steps)
                if spec.agent == "dreamer":  # the world model's open-loop prediction, as a PNG
                    try:
                        seen, taken = openl.record(client, eval_env, openl.STEPS, seed=10_000 + steps)
                        openl.predict_episode(client, seen, taken, folder / "openl" / f"step{steps:07d}.png",
                                              title=f"{spec.env} {spec.variant} seed {spec.seed}, step {steps}")
                    except (grpc.RpcError, OSError) as err:  # a figure is not worth the run
                        progress(f"{spec.variant:>8} seed {spec.seed} | no open-loop figure at step {steps}: {err}")
                s = client.status()
                elapsed = time.monotonic() - start
                row = {
                    "type": "eval",
                    "agent_steps": steps,
                    "env_steps": steps * repeat,
                    "wall_s": round(elapsed, 1),
                    "gradient_steps": s.gradient_steps,
                    "steps_ingested": s.steps_ingested,
                    "model_version": s.model_version,
                    "train_ratio": s.train_ratio,
                    "waited_s": round(waited, 1),
                    "losses": dict(s.losses),
                    "episodes": [{k: v for k, v in e.items() if k != "actions"} for e in episodes],
                    "trace": episodes[0]["actions"].tolist(),
                }
                for key in ("return", "length", "mean_abs_change", "smoothness", "energy"):
                    row[f"{key}_mean"] = float(np.mean([e[key] for e in episodes]))
                row["return_std"] = float(np.std([e["return"] for e in episodes]))
                log(row)
                evals.append(row)
                rate = s.gradient_steps / elapsed if elapsed > 0 else 0.0
                left = elapsed / steps * (spec.steps - steps) if steps else float("nan")
                meter.set_postfix(eval=f"{row['return_mean']:.1f}", ratio=f"{s.train_ratio:.0f}",
                                  grads=s.gradient_steps)
                progress(f"{spec.variant:>8} seed {spec.seed} | step {steps:>7}/{spec.steps} | eval "
                         f"{row['return_mean']:7.1f} ± {row['return_std']:5.1f} | {rate:5.2f} grad/s | "
                         f"{elapsed / 60:5.1f} min, ~{left / 60:5.1f} min left")
            if due:
                next_eval = (steps // spec.eval_every + 1) * spec.eval_every
            if steps >= spec.steps:
                break
            driver(steps=min(next_eval, spec.steps) - steps)
        meter.close()
        if spec.envs > 1:
            driver.close()
        else:
            driver.agent.close()
        final = client.status()
        seconds = time.monotonic() - start
    if spec.envs > 1:
        train_envs.close()
    metrics.close()
    last = evals[-1]
    summary = {
        **asdict(spec),
        "env_steps": spec.steps * repeat,
        "wall_s": round(seconds, 1),
        "gradient_steps": final.gradient_steps,
        "steps_ingested": final.steps_ingested,
        "gradient_steps_per_s": final.gradient_steps / seconds,
        "random_mean": float(np.mean(rand)),
        "final": {k: last[k] for k in last if k.endswith("_mean") or k == "return_std"},
    }
    # Written last: its presence is what marks the run as done.
    (folder / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m reswm_client.experiment", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--name", required=True, help="experiment name: the folder under --root")
    p.add_argument("--root", default="runs")
    p.add_argument("--env", action="append", required=True, help="repeatable")
    p.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE", help="for every env")
    p.add_argument("--variants", default="full", help=f"comma-separated, of {', '.join(VARIANTS)}")
    p.add_argument("--seeds", default="0", help="comma-separated")
    p.add_argument("--preset", default="cpu")
    p.add_argument("--agent", default="dreamer", choices=["dreamer", "sac", "rad", "deepmdp"],
                   help="the world model, or a model-free pixel agent the ResWM module plugs into")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="server config override")
    p.add_argument("--steps", type=int, default=16000, help="agent steps of training per run")
    p.add_argument("--eval-every", type=int, default=2000)
    p.add_argument("--eval-episodes", type=int, default=3)
    p.add_argument("--random-episodes", type=int, default=5)
    p.add_argument("--parallel", type=int, default=1, help="runs side by side (each has its own server)")
    p.add_argument("--envs", type=int, default=1, help="training envs per run, stepped together from one process")
    p.add_argument("--progress", action="store_true", help="a progress bar (runs one after another only)")
    p.add_argument("--threads", type=int, default=None,
                   help="each run's trainer threads (train.threads); not part of what a run is, so a run "
                        "resumes with any. One run with 2 threads beats two side by side on 2 cores (README Speed)")
    args = p.parse_args(argv)

    variants = [v.strip() for v in args.variants.split(",")]
    bad = [v for v in variants if v not in VARIANTS]
    if bad:
        p.error(f"unknown variants {bad}; expected some of {VARIANTS}")
    env_args = env_kwargs(args.env_arg)
    specs = [
        RunSpec(env, env_args, v, int(seed), args.preset, args.steps, args.eval_every, args.eval_episodes,
                args.random_episodes, args.set, args.agent, args.envs)
        # Seed-major: a sweep stopped part-way has every variant for its first seeds.
        for env in args.env for seed in args.seeds.split(",") for v in variants
    ]
    root = pathlib.Path(args.root)
    try:
        plans = [plan(s, s.folder(root, args.name)) for s in specs]
    except ValueError as err:
        p.error(str(err))
    for spec, what in zip(specs, plans, strict=True):
        if what == "extend":
            _extend(spec, spec.folder(root, args.name))
    todo = [s for s, what in zip(specs, plans, strict=True) if what != "done"]
    extended = plans.count("extend")
    print(f"{len(specs)} runs, {len(specs) - len(todo)} already done, {len(todo)} to go"
          + (f" ({extended} of them go on to --steps {args.steps})" if extended else ""), flush=True)
    if args.parallel <= 1:
        for spec in todo:
            run_one(spec, spec.folder(root, args.name), progress=_print, bar=args.progress, threads=args.threads)
        return 0
    # Side by side: each run in a process of its own, at most --parallel at a time.
    with ProcessPoolExecutor(args.parallel, mp_context=mp.get_context("spawn"),
                             initializer=_exit_with_parent, initargs=(os.getpid(),)) as pool:
        futures = [pool.submit(_run_in_worker, spec, spec.folder(root, args.name), args.threads) for spec in todo]
        failed = 0
        for spec, future in zip(todo, futures, strict=True):
            try:
                future.result()
            except Exception as err:  # one failed run does not stop the sweep
                print(f"{spec.variant} seed {spec.seed} on {spec.env} failed: {err!r}", flush=True)
                failed += 1
    return 1 if failed else 0


def _print(line: str) -> None:
    print(line, flush=True)


class RunFailed(Exception):
    """A run's error as text: the pool pickles what a worker raises, and a gRPC error holds a lock."""


def _exit_with_parent(parent: int) -> None:
    """A pool worker goes when the sweep does, however it ends: a worker outlives a SIGTERMed
    parent (or one SIGKILLed) and would go on with its run, holding the run's folder. Its
    server then sees its own parent gone and shuts down with a checkpoint (--parent-pid)."""
    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(0.5)
        os._exit(1)

    threading.Thread(target=watch, daemon=True, name="exit-with-parent").start()


def _run_in_worker(spec: RunSpec, folder: pathlib.Path, threads: int | None) -> dict:
    try:
        return run_one(spec, folder, _print, threads=threads)
    except Exception as err:
        _print(f"{spec.variant} seed {spec.seed}:\n{traceback.format_exc()}")
        raise RunFailed(f"{type(err).__name__}: {err}") from None


if __name__ == "__main__":
    raise SystemExit(main())
