"""A fleet of env workers on Ray, all against one agent server (seed_rl's shape: one
central learner, many remote actors over gRPC).

    python -m reswm_client.fleet --server 127.0.0.1:50051 --workers 4 --envs-per-worker 8 \\
        --env dmc/cartpole-swingup --env-arg obs_type=state --steps 100000 [--ray-address ADDR]

Each worker is a Ray actor that steps its own vector env (``VectorDriver``: one session per
env, one Act and one Observe call per step for all of them) and reports every step to a
``Tally`` actor, which the driver polls for one progress bar over the fleet. Workers are
spread over the cluster's nodes. A worker that dies (its process killed, its node lost) is
restarted by Ray, opens new sessions and steps what is left of its share; the server
reclaims the dead worker's sessions after ``act.session_idle_s`` and stores their unfinished
episodes as truncated.

Without ``--ray-address`` the fleet starts a Ray of its own on this machine, bound to
loopback only. A cluster of several machines is started with ``ray start`` (README).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
import uuid
from dataclasses import asdict, dataclass, field

import numpy as np

from reswm_client.runner import Summary


def init_ray(address: str | None = None, num_cpus: int | None = None):
    """Connects to the Ray at ``address``, or starts one here that listens on 127.0.0.1 only.
    Ray resolves even a given loopback address to the machine's network address unless
    told that this is a one-machine cluster (the variable is read when ray is imported)."""
    if address is None:
        os.environ.setdefault("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    import ray

    if address is None:
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False,
                 _node_ip_address="127.0.0.1", configure_logging=False)
    else:
        ray.init(address=address, log_to_driver=False, configure_logging=False)
    return ray


@dataclass
class FleetSummary(Summary):
    restarts: int = 0
    per_worker: list[int] = field(default_factory=list)  # steps each worker reported
    nodes: list[str] = field(default_factory=list)  # the Ray node each worker last ran on
    # Steps into the episode each env was in when its worker closed (0: it had just reset).
    unfinished: list[int] = field(default_factory=list)

    def __str__(self) -> str:
        rate = self.env_steps / self.seconds if self.seconds else 0.0
        return (f"{self.env_steps} agent steps, {self.episodes} episodes in {self.seconds:.1f} s ({rate:.0f} steps/s) "
                f"from {len(self.per_worker)} workers on {len(set(self.nodes))} nodes, {self.restarts} restarts; "
                f"return mean {self.mean_return:.1f}")


def _actors(ray):
    """The Ray actor classes, defined once ray is imported (and its env variables read)."""

    @ray.remote(num_cpus=0)
    class Tally:
        """What every worker has done: steps, finished episodes' returns, incarnations."""

        def __init__(self, workers: int):
            self.steps = [0] * workers
            self.returns: list[float] = []
            self.starts = [0] * workers
            self.pids = [0] * workers
            self.nodes = [""] * workers
            self.unfinished: list[int] = []

        def started(self, worker: int, pid: int, node: str) -> int:
            """Counts a worker's incarnation; returns which one this is (1 for its first)."""
            self.starts[worker] += 1
            self.pids[worker], self.nodes[worker] = pid, node
            return self.starts[worker]

        def add(self, worker: int, steps: int, returns: list[float]) -> None:
            self.steps[worker] += steps
            self.returns.extend(returns)

        def steps_of(self, worker: int) -> int:
            return self.steps[worker]

        def closed(self, unfinished: list[int]) -> None:
            self.unfinished.extend(unfinished)

        def snapshot(self) -> dict:
            return {"steps": list(self.steps), "returns": list(self.returns), "starts": list(self.starts),
                    "pids": list(self.pids), "nodes": list(self.nodes),
                    "unfinished": list(self.unfinished)}

    @ray.remote(num_cpus=1, scheduling_strategy="SPREAD")
    class EnvWorker:
        """``n`` envs in one process, one session each, against the server."""

        def __init__(self, index: int, server: str, token: str | None, env_id: str, env_args: dict, n: int,
                     mode: str, seed: int, tally: str):
            from reswm_client.client import AgentClient
            from reswm_client.vector import VectorDriver, make_vector_env

            # By name, not by handle: a restart rebuilds the worker from its arguments.
            self.index, self.tally = index, ray.get_actor(tally)
            self.envs = make_vector_env(env_id, n, env_args, mode)
            self.client = AgentClient(server, token=token).wait_ready()
            self.driver = VectorDriver(self.envs, self.client)
            self._returns: list[float] = []
            self._in_flight = None
            self.driver.on_episode(lambda ep: self._returns.append(ep.ret))
            self.driver.on_step(self._report)
            # A restarted worker starts its envs from other seeds than its first life did.
            node = ray.get_runtime_context().get_node_id()
            life = ray.get(self.tally.started.remote(index, os.getpid(), node))
            self.driver.reset(seed=seed + 10_000 * index + 1_000_000 * (life - 1))

        def _report(self, step) -> None:
            # At most one report in flight: a worker killed mid-run leaves at most two step
            # batches the server took and the tally never heard of (this one, and the next).
            if self._in_flight is not None:
                ray.get(self._in_flight)
            # (the step's own finished episodes come after on_step: they go with the next)
            self._in_flight = self.tally.add.remote(self.index, len(step.rewards), self._returns)
            self._returns = []

        def run(self, target: int) -> int:
            """Steps until the tally holds ``target`` steps of this worker, whichever of its
            lives took them (so Ray may run it again after a restart)."""
            left = target - ray.get(self.tally.steps_of.remote(self.index))
            if left > 0:
                self.driver(steps=left)
            # Waited for: the tally has all of this worker's reports before run returns.
            ray.get(self.tally.add.remote(self.index, 0, self._returns))
            self._returns = []
            return self.driver.steps

        def close(self) -> None:
            unfinished = self.driver.episode_steps.tolist()
            self.driver.close()
            self.envs.close()
            ray.get(self.tally.closed.remote(unfinished))

    return Tally, EnvWorker


def _restarts(snap: dict) -> int:
    """Lives after the first, over the workers (the first may not have begun yet)."""
    return sum(max(n - 1, 0) for n in snap["starts"])


class Fleet:
    """K workers of N envs each; ``run(steps)`` steps ``steps`` agent steps over the fleet."""

    def __init__(self, ray, server: str, workers: int, envs_per_worker: int, env_id: str, env_args: dict | None = None,
                 mode: str | None = None, seed: int = 0, token: str | None = None, max_restarts: int = 3):
        from reswm_client.vector import default_mode

        self.ray = ray
        self.k, self.n = workers, envs_per_worker
        self.max_restarts = max_restarts
        Tally, EnvWorker = _actors(ray)
        name = f"reswm-fleet-tally-{uuid.uuid4().hex[:12]}"
        self.tally = Tally.options(name=name).remote(workers)
        mode = mode or default_mode(env_id, env_args or {})
        restartable = EnvWorker.options(max_restarts=max_restarts, max_task_retries=-1)
        self.workers = [restartable.remote(i, server, token, env_id, env_args or {}, envs_per_worker, mode, seed,
                                         name) for i in range(workers)]

    def snapshot(self) -> dict:
        return self.ray.get(self.tally.snapshot.remote())

    def run(self, steps: int, progress: bool = True, on_progress=None) -> FleetSummary:
        """Each worker steps its share, rounded up to whole steps of its envs. A worker that
        dies is restarted by Ray, which runs its ``run`` again: the new life steps what the
        tally says is left of the share."""
        from tqdm import tqdm

        ray = self.ray
        share = -(-steps // (self.k * self.n)) * self.n
        before = self.snapshot()
        base = before["steps"]
        pending = [w.run.remote(b + share) for w, b in zip(self.workers, base, strict=True)]
        bar = tqdm(total=share * self.k, unit="step", disable=not progress, dynamic_ncols=True)
        start = time.monotonic()
        while pending:
            ready, pending = ray.wait(pending, num_returns=len(pending), timeout=0.5)
            snap = self.snapshot()
            bar.update(sum(snap["steps"]) - sum(base) - bar.n)
            restarts = _restarts(snap) - _restarts(before)
            if snap["returns"]:
                bar.set_postfix(eps=len(snap["returns"]), ret=f"{np.mean(snap['returns'][-20:]):.1f}",
                                restarts=restarts)
            if on_progress is not None:
                on_progress(snap)
            ray.get(ready)  # a worker past its max_restarts raises here
        bar.close()
        seconds = time.monotonic() - start
        snap = self.snapshot()
        per = [s - b for s, b in zip(snap["steps"], base, strict=True)]
        return FleetSummary(env_steps=sum(per), episodes=len(snap["returns"]), returns=snap["returns"], seconds=seconds,
                            restarts=_restarts(snap) - _restarts(before), per_worker=per,
                            nodes=snap["nodes"], unfinished=snap["unfinished"])

    def close(self) -> list[int]:
        """Closes every worker's sessions and envs; returns how far each env was into its
        episode (the server stores one that is 2 steps or more long as truncated)."""
        self.ray.get([w.close.remote() for w in self.workers])
        unfinished = self.snapshot()["unfinished"]
        for w in self.workers:
            self.ray.kill(w, no_restart=True)
        return unfinished


def main(argv: list[str] | None = None) -> int:
    from reswm_client.runner import env_kwargs
    from reswm_client.vector import MODES

    p = argparse.ArgumentParser(prog="python -m reswm_client.fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--server", default="127.0.0.1:50051", help="the agent server, as every worker reaches it")
    p.add_argument("--token", default=None, help="the server's token (default: $RESWM_TOKEN)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--envs-per-worker", type=int, default=8)
    p.add_argument("--env", default="dmc/cartpole-swingup")
    p.add_argument("--env-arg", action="append", default=[], metavar="KEY=VALUE")
    p.add_argument("--vector", choices=MODES, default=None, help="how each worker steps its envs")
    p.add_argument("--steps", type=int, default=100_000, help="agent steps over the whole fleet")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--ray-address", default=None, help="a running Ray cluster (else one starts here, on loopback)")
    p.add_argument("--num-cpus", type=int, default=None, help="the local Ray's CPUs (default: all)")
    p.add_argument("--max-restarts", type=int, default=3, help="per worker")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--out", default=None, help="also write the summary and the server's counts here, as JSON")
    args = p.parse_args(argv)

    ray = init_ray(args.ray_address, args.num_cpus)
    token = os.environ.get("RESWM_TOKEN", "") if args.token is None else args.token
    fleet = Fleet(ray, args.server, args.workers, args.envs_per_worker, args.env, env_kwargs(args.env_arg),
                  args.vector, args.seed, token, args.max_restarts)
    summary = fleet.run(args.steps, progress=not args.no_progress)
    summary.unfinished = fleet.close()
    print(f"summary: {summary}")
    from reswm_client.client import AgentClient

    with AgentClient(args.server, token=token) as client:
        st = client.status()
    print(f"server: {st.steps_ingested} steps ingested, {st.episodes_stored} episodes stored, "
          f"{st.sessions_reclaimed} sessions reclaimed, {st.gradient_steps} gradient steps, model version "
          f"{st.model_version}")
    if args.out:
        server = {k: getattr(st, k) for k in ("steps_ingested", "episodes_stored", "replay_steps", "open_sessions",
                                              "sessions_reclaimed", "gradient_steps", "model_version")}
        with open(args.out, "w") as f:
            json.dump({"fleet": {**asdict(summary), "returns": len(summary.returns)}, "server": server}, f, indent=2)
    ray.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
