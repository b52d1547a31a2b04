"""Standard gRPC health checking (grpc.health.v1) on the agent server."""
import time

import grpc
import numpy as np
import pytest
from gymnasium import spaces

from reswm_client import AgentClient
from reswm_client._proto import agent_pb2 as pb


def test_health_reports_serving_for_the_server_and_the_agent_service(client):
    assert client.health() == "SERVING"
    assert client.health("reswm.v1.Agent") == "SERVING"
    with pytest.raises(grpc.RpcError) as err:
        client.health("no.such.Service")
    assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_a_failed_trainer_turns_health_to_not_serving(server_factory):
    # A learning rate of 1e30 blows the weights up on the first update, so the second
    # step's world-model loss is not finite and the trainer stops with an error.
    server = server_factory(args=["--set", "train.lr_model=1e30", "--set", "train.prefill_steps=16"])
    obs_space = spaces.Box(-1.0, 1.0, (4,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    rng = np.random.default_rng(0)
    with AgentClient(server.address, timeout=30) as c:
        agent = c.open_session(obs_space, act_space)
        for t in range(40):
            agent.act(rng.uniform(-1, 1, 4).astype(np.float32))
            agent.observe(rng.uniform(-1, 1, 4).astype(np.float32), 0.0, False, t % 20 == 19)
        deadline = time.monotonic() + 30
        while c.status().trainer_state != pb.FAILED and time.monotonic() < deadline:
            time.sleep(0.05)
        status = c.status()
        assert status.trainer_state == pb.FAILED
        assert "not finite" in status.trainer_message, status.trainer_message
        # One bad step is skipped; only a run of train.max_skipped_steps (10) of them fails it.
        assert "10 gradient steps in a row were not finite" in status.trainer_message
        assert status.skipped_steps == 10
        deadline = time.monotonic() + 5  # health polls the trainer's state every 250 ms
        while c.health() != "NOT_SERVING" and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.health() == "NOT_SERVING"
        assert c.health("reswm.v1.Agent") == "NOT_SERVING"
        # Acting still answers (with the last good weights), and ingestion goes on.
        agent.act(rng.uniform(-1, 1, 4).astype(np.float32))
        assert agent.observe(rng.uniform(-1, 1, 4).astype(np.float32), 0.0, False, False) == 41
