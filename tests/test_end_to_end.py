"""Real envs through gRPC into the real agent-server, and what comes back."""
import signal
import threading
import time

import grpc
import numpy as np
import pytest

import reswm_envs
from helpers import assert_residual_chain, run_episode, wait_for_gradient_steps
from reswm_client import AgentClient
from reswm_client._proto import agent_pb2 as pb


def test_full_dmc_episode_from_pixels(client):
    env = reswm_envs.make("dmc/cartpole-swingup")  # default action repeat 2
    agent = client.open_session(env.observation_space, env.action_space)
    records, _ = run_episode(agent, env, seed=0)
    # 1000 env steps at action repeat 2.
    assert len(records) == 1000 // env.action_repeat
    for rec, env_action in records:
        assert env.action_space.contains(env_action)
        assert np.all(np.abs(rec.action) < 1.0)
        # The box is [-1, 1]: the env action is a_t itself.
        np.testing.assert_allclose(env_action, rec.action, atol=1e-6)
    assert_residual_chain(records)
    versions = [rec.policy_version for rec, _ in records]
    assert versions == sorted(versions), "policy versions go backwards"

    status = client.status()
    assert status.steps_ingested == len(records)
    assert status.episodes_stored == 1
    assert status.replay_steps == len(records)
    assert list(status.spec.observation.shape) == [64, 64, 3]
    # The stored episode is past the tiny preset's prefill: the trainer takes gradient steps.
    status = wait_for_gradient_steps(client, 1, timeout=30)
    assert status.trainer_state == pb.TRAINING and status.gradient_steps > 0
    assert np.isfinite(status.losses["wm/total"])
    # Swingup's rewards vary within a batch, so the reward head's fit is reported (1 at best).
    assert status.losses["wm/reward_fit"] <= 1.0


def test_full_atari_episode_with_discrete_actions(client):
    env = reswm_envs.make("atari/pong")
    agent = client.open_session(env.observation_space, env.action_space)
    records, _ = run_episode(agent, env, seed=1, max_steps=1500)
    assert len(records) >= 750  # a full Pong episode at frame skip 4, or the 1500 cap
    for rec, env_action in records:
        assert env.action_space.contains(env_action)
        onehot = np.zeros(env.action_space.n, np.float32)
        onehot[env_action] = 1.0
        np.testing.assert_array_equal(rec.action, onehot)
        assert rec.residual.shape == (env.action_space.n,)
    assert client.status().steps_ingested == len(records)
    # A policy that never changes its mind would be suspicious: it samples.
    assert len({a for _, a in records}) > 1


def test_two_clients_keep_independent_episode_state(server):
    results, errors = {}, []

    def drive(name, seed):
        try:
            with AgentClient(server.address) as c:
                env = reswm_envs.make("dmc/cartpole-swingup")
                agent = c.open_session(env.observation_space, env.action_space)
                results[name] = run_episode(agent, env, seed=seed, max_steps=150)[0]
        except Exception as err:  # surfaced below, with the thread's name
            errors.append((name, err))

    threads = [threading.Thread(target=drive, args=(n, s)) for n, s in (("a", 1), ("b", 2))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    # Each chain composes with its own a_{t-1}: interleaved steps did not mix them up.
    for name in ("a", "b"):
        assert len(results[name]) == 150
        assert_residual_chain(results[name])
    a = np.array([r.action for r, _ in results["a"]])
    b = np.array([r.action for r, _ in results["b"]])
    assert not np.allclose(a, b)
    with AgentClient(server.address) as c:
        assert c.status().steps_ingested == 300


def test_one_call_acts_for_many_sessions(client):
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    sessions = [client.open_session(env.observation_space, env.action_space) for _ in range(4)]
    obs = [env.reset(seed=i)[0] for i in range(4)]
    for _ in range(5):
        actions = client.act_many(list(zip(sessions, obs, strict=True)))
        assert len(actions) == 4
        client.observe_many([(s, o, 0.5, False, False) for s, o in zip(sessions, obs, strict=True)])
    for s in sessions:
        assert s.last is not None
    assert client.status().steps_ingested == 20
    assert client.status().open_sessions == 4


def test_eval_sessions_are_deterministic_and_store_nothing(client):
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    traces = []
    for _ in range(2):
        agent = client.open_session(env.observation_space, env.action_space, eval=True)
        records, _ = run_episode(agent, env, seed=7, max_steps=40)
        traces.append(np.array([r.action for r, _ in records]))
        agent.close()
    # No training session: the weights stay at version 0 and eval repeats itself exactly.
    np.testing.assert_array_equal(traces[0], traces[1])
    status = client.status()
    assert status.steps_ingested == 0 and status.episodes_stored == 0


def test_a_second_env_spec_is_refused_with_both_specs(client):
    dmc = reswm_envs.make("dmc/cartpole-swingup")
    client.open_session(dmc.observation_space, dmc.action_space)
    atari = reswm_envs.make("atari/pong")
    with pytest.raises(grpc.RpcError) as err:
        client.open_session(atari.observation_space, atari.action_space)
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "[64, 64, 3]" in err.value.details() and "[64, 64, 1]" in err.value.details()


def test_protocol_misuse_gets_clear_errors_and_the_session_survives(client):
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    agent = client.open_session(env.observation_space, env.action_space)
    obs, _ = env.reset(seed=0)

    def code_of(call):
        with pytest.raises(grpc.RpcError) as err:
            call()
        return err.value.code(), err.value.details()

    code, msg = code_of(lambda: agent.observe(obs, 0.0, False, False))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "Observe without an Act" in msg
    code, msg = code_of(lambda: agent.act(np.zeros(3, np.float32)))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "[5]" in msg and "[3]" in msg
    agent.act(obs)
    code, msg = code_of(lambda: agent.act(obs))
    assert code == grpc.StatusCode.FAILED_PRECONDITION and "Act again before Observe" in msg
    code, msg = code_of(lambda: agent.observe(obs, float("nan"), False, False))
    assert code == grpc.StatusCode.INVALID_ARGUMENT and "reward must be finite" in msg
    # After all that, the session goes on where it was.
    agent.observe(obs, 1.0, False, False)
    agent.act(obs)
    agent.observe(obs, 1.0, False, True)
    status = client.status()
    assert status.steps_ingested == 2 and status.episodes_stored == 1
    agent.close()
    code, _ = code_of(lambda: agent.act(obs))
    assert code == grpc.StatusCode.NOT_FOUND


def test_sigterm_stops_the_server_and_joins_the_trainer(server):
    with AgentClient(server.address) as c:
        env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
        agent = c.open_session(env.observation_space, env.action_space)
        run_episode(agent, env, seed=0, max_steps=200)
        assert wait_for_gradient_steps(c, 1, timeout=30).trainer_state == pb.TRAINING
    start = time.monotonic()
    server.proc.send_signal(signal.SIGTERM)
    rc = server.proc.wait(10)
    elapsed = time.monotonic() - start
    assert rc == 0 and elapsed < 5, (rc, elapsed)
    assert server.wait_for("trainer joined", timeout=2), "".join(server.log[-10:])
