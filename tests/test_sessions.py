"""Session lifecycle: partial episodes at close, idle sessions reclaimed, long episodes chunked."""
import time

import grpc
import numpy as np
import pytest
from gymnasium import spaces

from reswm_client import AgentClient

OBS = spaces.Box(-1.0, 1.0, (3,), np.float32)
ACT = spaces.Box(-1.0, 1.0, (1,), np.float32)


def _steps(agent, n, rng, end_last=False):
    for t in range(n):
        agent.act(rng.uniform(-1, 1, 3).astype(np.float32))
        agent.observe(rng.uniform(-1, 1, 3).astype(np.float32), 1.0, False, end_last and t == n - 1)


def test_closing_mid_episode_stores_its_complete_transitions(client):
    rng = np.random.default_rng(0)
    agent = client.open_session(OBS, ACT)
    _steps(agent, 7, rng)
    agent.act(rng.uniform(-1, 1, 3).astype(np.float32))  # an action without its outcome
    agent.close()
    st = client.status()
    # 7 answered actions; the 7th transition's next observation came with the 8th Act.
    assert (st.episodes_stored, st.replay_steps, st.open_sessions) == (1, 7, 0)
    other = client.open_session(OBS, ACT)
    _steps(other, 5, rng)  # after an Observe, o_5 never comes: 4 complete transitions
    other.close()
    assert client.status().replay_steps == 7 + 4


def test_an_idle_session_is_reclaimed_and_its_episode_kept(server_factory):
    server = server_factory(args=["--set", "act.session_idle_s=1"])
    rng = np.random.default_rng(0)
    with AgentClient(server.address, timeout=30) as c:
        gone = c.open_session(OBS, ACT)
        _steps(gone, 6, rng)
        live = c.open_session(OBS, ACT)
        deadline = time.monotonic() + 4
        while time.monotonic() < deadline:  # the live client keeps calling
            _steps(live, 1, rng)
            time.sleep(0.05)
        st = c.status()
        assert st.sessions_reclaimed == 1 and st.open_sessions == 1
        assert st.episodes_stored == 1 and st.replay_steps == 5
        with pytest.raises(grpc.RpcError) as err:
            gone.act(rng.uniform(-1, 1, 3).astype(np.float32))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND
        assert f"no open session {gone.id}" in err.value.details()
        _steps(live, 1, rng)  # the other session still works


def test_an_episode_that_never_ends_is_stored_in_chunks(server_factory):
    server = server_factory(args=["--set", "replay.max_episode_steps=10"])
    rng = np.random.default_rng(0)
    with AgentClient(server.address, timeout=30) as c:
        agent = c.open_session(OBS, ACT)
        _steps(agent, 25, rng)
        st = c.status()
        # Chunks are cut when the 11th and 21st steps' observations arrive.
        assert (st.episodes_stored, st.replay_steps) == (2, 20)
        _steps(agent, 5, rng, end_last=True)
        st = c.status()
        assert (st.episodes_stored, st.replay_steps, st.steps_ingested) == (3, 30, 30)
