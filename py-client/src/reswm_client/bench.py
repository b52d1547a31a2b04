"""Benchmarks of the serving path, from the Python client: programs that print tables.

    python -m reswm_client.bench latency      # Act p50/p99 over loopback gRPC, alone and while training
                                              # (--repeat 5: median over 5 servers; --set act.poll_us=0)
    python -m reswm_client.bench throughput   # aggregate actions/s with 1, 8 and 32 concurrent clients
    python -m reswm_client.bench client-loop  # runner steps/s against raw env stepping with rendering
    python -m reswm_client.bench vector       # actions/s from one process stepping 1, 8 and 32 envs
    python -m reswm_client.bench env-ranges   # largest |observation| and |reward| real envs produce
    python -m reswm_client.bench soak --minutes 30   # server RSS while clients churn sessions
    python -m reswm_client.bench all

Each starts its own server (preset ``cpu`` unless --preset says otherwise) with a 64x64x3
observation and a 6-dim action (cheetah's). Only the client's call is timed: observation
encoding, the RPC, the server's batching and forward pass, and decoding the reply.
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import pathlib
import tempfile
import threading
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

from reswm_client.client import AgentClient
from reswm_client.driver import Driver, RandomAgent
from reswm_client.server import LocalServer
from reswm_client.vector import VectorDriver, make_vector_env

OBS = spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = spaces.Box(-1.0, 1.0, (6,), np.float32)


def _frames(n: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rng.integers(0, 256, OBS.shape, dtype=np.uint8) for _ in range(n)]


def _pct(ms: list[float]) -> tuple[float, float]:
    a = np.asarray(ms)
    return float(np.percentile(a, 50)), float(np.percentile(a, 99))


class _Frames(gym.Env):
    """Cycles through fixed frames: an env that costs nothing to step. Episodes are
    truncated every ``end_every`` steps (never, without it)."""

    observation_space = OBS
    action_space = ACT

    def __init__(self, frames: list[np.ndarray], end_every: int | None = None):
        self.frames, self.end_every, self.t = frames, end_every, 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        return self.frames[self.t % len(self.frames)], {}

    def step(self, action):
        self.t += 1
        done = self.end_every is not None and self.t % self.end_every == 0
        return self.frames[self.t % len(self.frames)], 0.0, False, done, {}


class _Timed:
    """An agent whose ``act`` calls are timed, in milliseconds."""

    def __init__(self, agent):
        self.agent, self.ms = agent, []

    def act(self, obs):
        start = time.perf_counter()
        action = self.agent.act(obs)
        self.ms.append((time.perf_counter() - start) * 1e3)
        return action

    def observe(self, *args):
        return self.agent.observe(*args)


def _time_acts(agent, frames, n: int, end_every: int | None = None) -> list[float]:
    """``n`` timed Acts, each followed by an untimed Observe; episodes end every ``end_every`` steps."""
    timed = _Timed(agent)
    Driver(_Frames(frames, end_every), timed)(steps=n)
    return timed.ms


def _latency_once(preset: str, n: int, sets: list[str], replay_log: bool = False) -> dict[str, list[float]]:
    # The trainer waits for prefill until an episode is stored, so "alone" means no
    # training at all; then episodes end and an unbounded train ratio keeps it busy.
    args = ["--set", "train.prefill_steps=200", "--set", "train.train_ratio=1e9"]
    log_dir = tempfile.TemporaryDirectory(prefix="reswm-bench-log-") if replay_log else None
    if log_dir is not None:  # every stored episode and every flush_every steps go to disk
        args += ["--replay-dir", log_dir.name]
    for kv in sets:
        args += ["--set", kv]
    frames = _frames(32)
    with LocalServer(preset=preset, args=tuple(args)) as server, AgentClient(server.address) as c:
        agent = c.open_session(OBS, ACT)
        _time_acts(agent, frames, 30)  # warm-up: model build, first passes
        noop = []
        for _ in range(n):
            start = time.perf_counter()
            c.health()
            noop.append((time.perf_counter() - start) * 1e3)
        alone = _time_acts(agent, frames, n)
        # Episodes now end every 100 steps: past prefill, the trainer starts.
        _time_acts(agent, frames, 300, end_every=100)
        deadline = time.monotonic() + 120
        while c.status().gradient_steps < 1 and time.monotonic() < deadline:
            time.sleep(0.1)
        g0 = c.status().gradient_steps
        training = _time_acts(agent, frames, n, end_every=100)
        assert c.status().gradient_steps > g0, "the trainer did not train while Act latency was measured"
    return {"noop": noop, "alone": alone, "training": training}


def latency(preset: str, n: int, repeat: int = 1, sets: list[str] = (), replay_log: bool = False) -> None:
    """Each repeat starts a fresh server; the table gives the median over repeats of each
    run's p50 and p99, and their range (this VM's timings drift by tens of percent)."""
    runs = [_latency_once(preset, n, list(sets), replay_log) for _ in range(repeat)]
    extra = f", {' '.join(sets)}" if sets else ""
    extra += ", replay log on disk" if replay_log else ""
    head = f"{n} calls" if repeat == 1 else f"{n} calls x {repeat} servers, median (range)"
    print(f"\n| Act over loopback gRPC, preset {preset}{extra}, 64x64x3 uint8, {head} | p50 ms | p99 ms |")
    print("|---|---:|---:|")
    for key, label in [
        ("noop", "no-op RPC (grpc.health.v1 Check)"),
        ("alone", "Act, trainer idle"),
        ("training", "Act, trainer running"),
    ]:
        p50s, p99s = zip(*(_pct(r[key]) for r in runs), strict=True)
        cell = lambda xs: f"{np.median(xs):.2f}" + (f" ({min(xs):.2f}-{max(xs):.2f})" if repeat > 1 else "")
        print(f"| {label} | {cell(p50s)} | {cell(p99s)} |")


def _client(address: str, steps: int, seed: int, start_at: float, out) -> None:
    frames = _frames(8, seed)
    with AgentClient(address) as c:
        agent = c.open_session(OBS, ACT)
        agent.act(frames[0])
        agent.observe(frames[1], 0.0, False, False)
        while time.time() < start_at:
            time.sleep(0.001)
        t0, cpu0 = time.perf_counter(), time.process_time()
        ms = _time_acts(agent, frames, steps)
        out.put((steps, time.perf_counter() - t0, ms, time.process_time() - cpu0))


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process, all its threads (Linux /proc)."""
    fields = pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def throughput(preset: str, steps: int, clients=(1, 8, 32)) -> None:
    """Beside the rates, the CPU time each step costs the client processes and the server
    (an Act and its Observe); on a CPU-bound machine ``cores / (client + server)`` is the
    most actions/s any number of such clients can reach, whatever the batching does."""
    cores = len(os.sched_getaffinity(0))
    print(f"\n| concurrent clients (processes), preset {preset} | actions / s (all) | vs 1 client | Act p50 ms | Act p99 ms "
          f"| sessions per forward pass | client CPU ms / step | server CPU ms / step "
          f"| CPU-bound ceiling, actions / s ({cores} cores) |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    base = None
    ctx = mp.get_context("spawn")
    for n in clients:
        with LocalServer(preset=preset) as server, AgentClient(server.address) as c:
            warm = c.open_session(OBS, ACT)
            warm.act(_frames(1)[0])  # the model is built before anyone is timed
            warm.close()
            out = ctx.Queue()
            start_at = time.time() + 3.0 + 0.1 * n  # every process imported and connected
            procs = [ctx.Process(target=_client, args=(server.address, steps, k, start_at, out)) for k in range(n)]
            for p in procs:
                p.start()
            while time.time() < start_at:
                time.sleep(0.001)
            server_cpu = _cpu_seconds(server.proc.pid)
            results = [out.get(timeout=600) for _ in procs]
            server_cpu = _cpu_seconds(server.proc.pid) - server_cpu
            for p in procs:
                p.join()
            st = c.status()
        total = sum(r[0] for r in results)
        wall = max(r[1] for r in results)
        rate = total / wall
        base = base or rate
        p50, p99 = _pct([m for r in results for m in r[2]])
        batch = st.act_items / max(st.act_forward_passes, 1)
        client_ms = sum(r[3] for r in results) / total * 1e3
        server_ms = server_cpu / total * 1e3
        ceiling = cores * 1e3 / (client_ms + server_ms)
        print(f"| {n} | {rate:.0f} | {rate / base:.1f}x | {p50:.2f} | {p99:.2f} | {batch:.1f} "
              f"| {client_ms:.2f} | {server_ms:.2f} | {ceiling:.0f} |")


def client_loop(preset: str, steps: int, env_id: str = "dmc/cartpole-swingup") -> None:
    from reswm_envs import make_env

    env = make_env(env_id)
    driver = Driver(env, RandomAgent(env.action_space, 0))
    driver.reset(seed=0)
    t0 = time.perf_counter()
    driver(steps=steps)
    raw = steps / (time.perf_counter() - t0)
    with LocalServer(preset=preset) as server, AgentClient(server.address) as c:
        agent = c.open_session(env.observation_space, env.action_space)
        obs, _ = env.reset(seed=0)
        agent.act(obs)  # the model is built before timing
        agent.observe(obs, 0.0, False, True)
        driver = Driver(env, agent)
        driver.reset(seed=1)
        t0 = time.perf_counter()
        driver(steps=steps)
        served = steps / (time.perf_counter() - t0)
    rep = getattr(env.unwrapped, "action_repeat", None) or getattr(env, "action_repeat", 1)
    print(f"\n| {env_id}, pixels 64x64x3, action repeat {rep}, {steps} agent steps | agent steps / s | ms / step |")
    print("|---|---:|---:|")
    print(f"| raw env (physics + rendering, random actions) | {raw:.0f} | {1e3 / raw:.2f} |")
    print(f"| env + Act + Observe against the server (preset {preset}) | {served:.0f} | {1e3 / served:.2f} |")
    print(f"| the agent's share per step | | {1e3 / served - 1e3 / raw:.2f} |")


ENV_RANGES = ("dmc/cartpole-swingup", "dmc/reacher-easy", "dmc/cheetah-run", "dmc/walker-walk", "dmc/finger-spin",
              "dmc/ball_in_cup-catch", "dmc/hopper-hop", "dmc/quadruped-run", "dmc/humanoid-run", "atari/pong",
              "atari/breakout", "atari/ms_pacman", "atari/video_pinball")


def env_ranges(steps: int, env_ids=ENV_RANGES) -> None:
    """What ``act.max_abs_value`` must leave room for: the largest magnitudes a random
    policy meets in real envs (dm-control from state, whose observations are floats;
    Atari frames are uint8, so only their rewards count)."""
    from reswm_envs import make_env

    print(f"\n| env (random policy, {steps} agent steps) | largest abs(observation) | largest abs(reward) per step |")
    print("|---|---:|---:|")
    for env_id in env_ids:
        dmc = env_id.startswith("dmc/")
        env = make_env(env_id, **({"obs_type": "state"} if dmc else {}))
        top_obs, top_reward = _largest(env, steps)
        env.close()
        print(f"| {env_id} | {f'{top_obs:.1f}' if dmc else '(uint8 frames)'} | {top_reward:.1f} |")


def _largest(env, steps: int) -> tuple[float, float]:
    """The largest abs(observation) and abs(reward) in ``steps`` random steps of ``env``."""
    top = [0.0, 0.0]

    def track(step):
        top[0] = max(top[0], float(np.abs(np.asarray(step.obs, np.float64)).max()))
        top[1] = max(top[1], abs(step.reward))

    driver = Driver(env, RandomAgent(env.action_space, 0))
    driver.on_step(track)
    driver.reset(seed=0)
    driver(steps=steps)
    return top[0], top[1]


def _rss_bytes(pid: int) -> int:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    return 0


def _churn(address: str, seed: int, stop: threading.Event, counts: dict) -> None:
    """A client that opens sessions, steps them a random while, then closes, finishes or
    abandons them (the server reclaims those after act.session_idle_s)."""
    rng = np.random.default_rng(seed)
    frames = _frames(4, seed)
    with AgentClient(address, timeout=120) as c:
        while not stop.is_set():
            agent = c.open_session(OBS, ACT)
            n = int(rng.integers(10, 300))
            ends = rng.integers(3)  # 0: close mid-episode, 1: finish the episode, 2: abandon
            # A finished episode ends at its time limit; the others are left open.
            Driver(TimeLimit(_Frames(frames), n) if ends == 1 else _Frames(frames), agent)(steps=n)
            if ends == 2:
                counts["abandoned"] += 1
                continue
            agent.close()
            counts["closed"] += 1


def soak(minutes: float, clients: int = 4, capacity: int = 20_000) -> None:
    """Clients churn sessions for ``minutes`` while the trainer runs; the table gives the
    server's resident memory every minute beside what replay holds."""
    args = ["--set", f"replay.capacity_steps={capacity}", "--set", "act.session_idle_s=5",
            "--set", "train.prefill_steps=500"]
    print(f"\nSoak: preset tiny, 64x64x3 frames, {clients} clients churning sessions, replay capacity {capacity} steps,"
          " act.session_idle_s=5\n")
    print("| minute | server RSS MiB | replay steps | replay MiB (frames, actions, rewards) | open sessions | reclaimed "
          "| closed / abandoned by clients | gradient steps |")
    print("|---:|---:|---:|---:|---:|---:|---:|---:|")
    with LocalServer(preset="tiny", args=tuple(args)) as server, AgentClient(server.address) as c:
        stop, counts = threading.Event(), {"closed": 0, "abandoned": 0}
        threads = [threading.Thread(target=_churn, args=(server.address, k, stop, counts)) for k in range(clients)]
        for t in threads:
            t.start()
        start = time.monotonic()
        for minute in range(int(minutes) + 1):
            while time.monotonic() < start + 60 * minute:
                time.sleep(0.5)
            st = c.status()
            rss = _rss_bytes(server.proc.pid) / 2**20
            replay_mib = st.replay_steps * (OBS.shape[0] * OBS.shape[1] * OBS.shape[2] + 4 * (2 * ACT.shape[0] + 1)) / 2**20
            print(f"| {minute} | {rss:.0f} | {st.replay_steps} | {replay_mib:.0f} | {st.open_sessions} | "
                  f"{st.sessions_reclaimed} | {counts['closed']} / {counts['abandoned']} | {st.gradient_steps} |", flush=True)
        stop.set()
        for t in threads:
            t.join()


def _vector_row(client: AgentClient, server_pid: int, env_id: str, env_args: dict, n: int, mode: str | None,
                seconds: float) -> dict:
    """One row: ``n`` envs stepped for ``seconds``, every action chosen by the server."""
    from reswm_envs import make_env

    envs = make_env(env_id, **env_args) if mode is None else make_vector_env(env_id, n, env_args, mode)
    if mode is None:
        driver = Driver(envs, client.open_session(envs.observation_space, envs.action_space))
    else:
        driver = VectorDriver(envs, client)
    driver.reset(seed=0)
    driver(steps=4 * n)  # warm: first passes at this batch size, subprocesses started
    children = [p.pid for p in getattr(envs, "processes", [])]
    st0 = client.status()
    cpu0, env0, srv0 = time.process_time(), sum(map(_cpu_seconds, children)), _cpu_seconds(server_pid)
    t0 = time.perf_counter()
    steps0 = driver.steps
    while time.perf_counter() - t0 < seconds:
        driver(steps=n)
    wall = time.perf_counter() - t0
    steps = driver.steps - steps0
    client_cpu = time.process_time() - cpu0 + sum(map(_cpu_seconds, children)) - env0
    server_cpu = _cpu_seconds(server_pid) - srv0
    st = client.status()
    if mode is None:
        driver.agent.close()
    else:
        driver.close()
    envs.close()
    passes = st.act_forward_passes - st0.act_forward_passes
    return {"rate": steps / wall, "client_ms": client_cpu / steps * 1e3, "server_ms": server_cpu / steps * 1e3,
            "batch": (st.act_items - st0.act_items) / max(passes, 1)}


VECTOR_ENVS = (("CartPole-v1", {}), ("dmc/cartpole-swingup", {"obs_type": "state"}),
               ("dmc/cartpole-swingup", {"obs_type": "pixels"}))


def vector(preset: str, seconds: float, envs=VECTOR_ENVS, counts=(1, 8, 32)) -> None:
    """Actions/s from one process stepping N envs (``VectorDriver``, one Act and one Observe
    call per step for all N) against N = 1 stepped by the plain ``Driver``. The server never
    trains here (prefill is out of reach), so the rates are of acting and stepping alone.
    gymnasium's CartPole costs next to nothing to step; dm-control's cartpole costs its
    physics and reward in Python, and from pixels its rendering."""
    cores = len(os.sched_getaffinity(0))
    args = ("--set", "train.prefill_steps=1000000000")
    print(f"\n| env, preset {preset}, one client process, {seconds:.0f} s per row | envs | stepping | actions / s "
          f"| vs N = 1 | sessions per forward pass | client CPU ms / step (with env subprocesses) "
          f"| server CPU ms / step | CPU-bound ceiling, actions / s ({cores} cores) |")
    print("|---|---:|---|---:|---:|---:|---:|---:|---:|")
    for env_id, env_args in envs:
        name = env_id + "".join(f", {v}" for v in env_args.values())
        with LocalServer(preset=preset, args=args) as server, AgentClient(server.address) as client:
            base = None
            for n in counts:
                for mode in [None] if n == 1 else ["sync", "async"]:
                    r = _vector_row(client, server.proc.pid, env_id, env_args, n, mode, seconds)
                    base = base or r["rate"]
                    ceiling = cores * 1e3 / (r["client_ms"] + r["server_ms"])
                    how = "Driver (one env)" if mode is None else f"VectorDriver, {mode}"
                    print(f"| {name} | {n} | {how} | {r['rate']:.0f} | {r['rate'] / base:.1f}x | {r['batch']:.1f} "
                          f"| {r['client_ms']:.2f} | {r['server_ms']:.2f} | {ceiling:.0f} |", flush=True)


def frames(env_id: str, steps: int, out: str) -> None:
    """Writes ``steps`` rendered 64x64x3 frames of ``env_id`` under random actions, raw and
    one after another, for ``bench-replay --frames`` (how well real frames compress)."""
    from reswm_envs import make_env

    env = make_env(env_id, obs_type="pixels")
    with open(out, "wb") as f:
        obs, _ = env.reset(seed=0)
        for _ in range(steps):
            f.write(np.ascontiguousarray(obs, dtype=np.uint8).tobytes())
            obs, _, terminated, truncated, _ = env.step(env.action_space.sample())
            if terminated or truncated:
                obs, _ = env.reset()
    print(f"{steps} frames of {env_id} ({obs.shape}) in {out}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("what", choices=["latency", "throughput", "client-loop", "vector", "env-ranges", "soak", "frames",
                                                   "all"])
    parser.add_argument("--preset", default="cpu")
    parser.add_argument("--calls", type=int, default=1000, help="timed Acts per latency row")
    parser.add_argument("--repeat", type=int, default=1, help="latency: fresh servers to take the median over")
    parser.add_argument("--replay-log", action="store_true", help="latency: the server writes its replay log")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="latency: server config override")
    parser.add_argument("--steps", type=int, default=300, help="Acts per client in the throughput rows")
    parser.add_argument("--loop-steps", type=int, default=1000)
    parser.add_argument("--range-steps", type=int, default=3000, help="env-ranges: agent steps per env")
    parser.add_argument("--minutes", type=float, default=30, help="soak: how long")
    parser.add_argument("--seconds", type=float, default=10, help="vector: timed seconds per row")
    parser.add_argument("--env", default="dmc/cartpole-swingup", help="frames: whose frames")
    parser.add_argument("--out", default="/tmp/reswm-frames.u8", help="frames: where they go")
    a = parser.parse_args(argv)
    if a.what in ("latency", "all"):
        latency(a.preset, a.calls, a.repeat, a.set, a.replay_log)
    if a.what in ("throughput", "all"):
        throughput(a.preset, a.steps)
    if a.what in ("client-loop", "all"):
        client_loop(a.preset, a.loop_steps)
    if a.what in ("vector", "all"):
        vector(a.preset, a.seconds)
    if a.what == "env-ranges":
        env_ranges(a.range_steps)
    if a.what == "soak":
        soak(a.minutes)
    if a.what == "frames":
        frames(a.env, a.range_steps, a.out)


if __name__ == "__main__":
    main()
