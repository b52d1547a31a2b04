"""Dynamic batching of Act: concurrent sessions share forward passes; a lone one never waits."""
import threading
import time

import numpy as np
from gymnasium import spaces

from reswm_client import AgentClient

OBS = spaces.Box(0, 255, (64, 64, 3), np.uint8)
ACT = spaces.Box(-1.0, 1.0, (2,), np.float32)


def _frame(rng):
    return rng.integers(0, 256, OBS.shape, dtype=np.uint8)


def test_concurrent_sessions_share_forward_passes(server_factory):
    # A 200 ms window is far longer than a tiny forward pass, so Acts released together
    # land in one window unless the engine serves them one by one.
    server = server_factory(args=["--set", "act.batch_window_us=200000"])
    n, steps = 8, 5
    barrier = threading.Barrier(n)
    errors = []

    def client_loop(k):
        try:
            rng = np.random.default_rng(k)
            with AgentClient(server.address, timeout=30) as c:
                agent = c.open_session(OBS, ACT)
                barrier.wait()
                for t in range(steps):
                    agent.act(_frame(rng))
                    agent.observe(_frame(rng), 0.0, False, t == steps - 1)
        except Exception as e:  # surfaced below, with the thread's index
            errors.append((k, e))

    threads = [threading.Thread(target=client_loop, args=(k,)) for k in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors
    with AgentClient(server.address) as c:
        st = c.status()
    assert st.act_items == n * steps
    # One by one this is n * steps passes; merging only what is already queued gave 17
    # here; with the window, about one pass per step.
    assert st.act_forward_passes <= 2 * steps, (st.act_forward_passes, st.act_items)


def test_lone_session_does_not_wait_for_the_window(server_factory):
    # With one session nobody else can join, so a 500 ms window must cost nothing.
    server = server_factory(args=["--set", "act.batch_window_us=500000"])
    rng = np.random.default_rng(0)
    with AgentClient(server.address, timeout=30) as c:
        agent = c.open_session(OBS, ACT)
        agent.act(_frame(rng))  # first call builds the model
        agent.observe(_frame(rng), 0.0, False, False)
        start = time.monotonic()
        for _ in range(10):
            agent.act(_frame(rng))
            agent.observe(_frame(rng), 0.0, False, False)
        assert time.monotonic() - start < 2.0  # 10 windows would be 5 s
        # A second, idle session could join, so now each Act waits out the window, and no longer.
        c.open_session(OBS, ACT)
        start = time.monotonic()
        for _ in range(3):
            agent.act(_frame(rng))
            agent.observe(_frame(rng), 0.0, False, False)
        elapsed = time.monotonic() - start
        assert 1.4 < elapsed < 3.0, elapsed
