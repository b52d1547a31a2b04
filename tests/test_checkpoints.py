"""Checkpoints over RPC and across restarts, against the real server."""
import os
import pathlib
import shutil
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
from gymnasium import spaces

import reswm_envs
from helpers import latest_checkpoint, run_episode, running, wait_for_gradient_steps
from reswm_client import AgentClient
from reswm_client._proto import agent_pb2 as pb
from reswm_client.server import default_binary, wait_until_free

# What every checkpoint folder holds: the learner's components, the trainer's, and what
# the checkpoint is of.
FILES = {"weights.ot", "optim_model.ot", "optim_actor.ot", "optim_critic.ot", "state.toml", "meta.toml", "config.toml"}
# A restarted server reloads its replay and would go on training at once; with ratio 0
# no gradient step is due any more, so its weights stay those of the checkpoint.
FROZEN = ["--set", "train.train_ratio=0"]


def train_a_little(client, steps=200, min_gradient_steps=10):
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    agent = client.open_session(env.observation_space, env.action_space)
    run_episode(agent, env, seed=0, max_steps=steps)
    wait_for_gradient_steps(client, min_gradient_steps, timeout=30)
    return env


def eval_actions(client, env, n=20):
    agent = client.open_session(env.observation_space, env.action_space, eval=True)
    records, _ = run_episode(agent, env, seed=5, max_steps=n)
    return np.array([r.action for r, _ in records])


def test_save_over_rpc_and_resume_after_restart(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    server = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with AgentClient(server.address) as c:
        env = train_a_little(c)
        reply = c.save_checkpoint()
        path = pathlib.Path(reply.path)
        assert path.parent == ckpt and reply.gradient_steps >= 10
        assert FILES <= {p.name for p in path.iterdir()}
        assert (ckpt / "latest").read_text().strip() == path.name
    server.stop()  # SIGTERM writes a final checkpoint
    assert server.wait_for("checkpoint .* at gradient step", timeout=1)
    final = (ckpt / "latest").read_text().strip()
    final_steps = int(final.removeprefix("ckpt-"))

    traces = []
    for _ in range(2):
        again = server_factory(args=["--checkpoint-dir", str(ckpt), *FROZEN])
        with AgentClient(again.address) as c:
            s = c.status()
            # Counters come back as they were at the final checkpoint, replay from its log.
            assert s.steps_ingested == 200
            assert s.gradient_steps == final_steps
            assert (s.replay_steps, s.episodes_stored) == (200, 1)
            assert s.spec.observation.shape == [5]
            # No session yet, and yet the model is there: it acts with the saved weights.
            traces.append(eval_actions(c, env))
        # Stop without training further, so the second start finds the same checkpoint.
        again.proc.kill()
        again.proc.wait()
    np.testing.assert_array_equal(traces[0], traces[1])


def test_load_over_rpc_replaces_the_weights(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    server = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with AgentClient(server.address) as c:
        env = train_a_little(c)
        saved = c.save_checkpoint()
        version = c.load_checkpoint(saved.path)
        assert version > 0
        # The next action is chosen by the loaded weights, under their new version.
        agent = c.open_session(env.observation_space, env.action_space, eval=True)
        agent.act(env.reset(seed=0)[0])
        assert agent.last.policy_version == version
        # A checkpoint dir stands for its latest checkpoint.
        assert c.load_checkpoint(str(ckpt)) > version
        with pytest.raises(grpc.RpcError) as err:
            c.load_checkpoint(str(tmp_path / "nothing-here"))
        assert err.value.code() == grpc.StatusCode.NOT_FOUND


def test_save_without_a_checkpoint_dir_is_a_precondition_failure(client):
    train_a_little(client, steps=80, min_gradient_steps=1)
    with pytest.raises(grpc.RpcError) as err:
        client.save_checkpoint()
    assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
    assert "--checkpoint-dir" in err.value.details()


def test_a_checkpoint_of_another_model_is_refused_at_start(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    server = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with AgentClient(server.address) as c:
        train_a_little(c, steps=80, min_gradient_steps=1)
        c.save_checkpoint()
    server.stop()
    with pytest.raises(RuntimeError, match="model config differs"):
        server_factory(args=["--checkpoint-dir", str(ckpt), "--set", "model.deter=48"])


def _latest_meta(ckpt):
    name, state = latest_checkpoint(ckpt)
    assert {"weights", "optim_model", "return_norm", "sampler", "counters"} <= state.keys()
    return name, state["counters"]


def test_kill_9_during_training_resumes_from_the_last_checkpoint(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    args = ["--checkpoint-dir", str(ckpt), "--set", "train.checkpoint_every=5"]
    server = server_factory(args=args)
    with AgentClient(server.address) as c:
        train_a_little(c, min_gradient_steps=12)
        st = c.status()
        assert st.trainer_state == pb.TRAINING
    server.proc.kill()  # SIGKILL mid-training: no final checkpoint, maybe a half-written one
    server.proc.wait()
    name, counters = _latest_meta(ckpt)
    assert counters["gradient_steps"] >= 10 and counters["gradient_steps"] % 5 == 0
    # `latest` only ever names a complete folder; temporaries are never picked.
    assert FILES <= {p.name for p in (ckpt / name).iterdir()}
    # What a kill -9 during a save would leave: a start removes it.
    leftover = ckpt / ".tmp-ckpt-000000099-4242-0"
    leftover.mkdir()
    (leftover / "weights.ot").write_bytes(b"half")
    traces = []
    for _ in range(2):
        again = server_factory(args=args + FROZEN)
        assert not leftover.exists()
        with AgentClient(again.address) as c:
            s = c.status()
            assert s.gradient_steps == counters["gradient_steps"]
            assert s.model_version == counters["model_version"]
            # The 200 steps the client sent all reached the replay log before the kill,
            # some of them after the checkpoint: the log's count is the one kept.
            assert s.steps_ingested == 200 >= counters["steps_ingested"]
            assert (s.replay_steps, s.episodes_stored) == (200, 1)
            env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
            traces.append(eval_actions(c, env))
        again.proc.kill()
        again.proc.wait()
        assert _latest_meta(ckpt)[0] == name  # nothing trained, nothing written
    np.testing.assert_array_equal(traces[0], traces[1])


def test_a_failing_trainer_leaves_the_last_good_checkpoint(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    healthy = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with AgentClient(healthy.address) as c:
        train_a_little(c)
    healthy.stop()  # the good checkpoint
    name, counters = _latest_meta(ckpt)
    # Resumed with lr 1e30 (not part of the model, so the checkpoint loads): the first
    # update blows the weights up and the trainer fails within its first steps.
    server = server_factory(args=["--checkpoint-dir", str(ckpt), "--set", "train.checkpoint_every=1",
                                  "--set", "train.lr_model=1e30", "--set", "train.prefill_steps=16"])
    with AgentClient(server.address) as c:
        env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
        agent = c.open_session(env.observation_space, env.action_space)
        run_episode(agent, env, seed=0, max_steps=40)
        deadline = time.monotonic() + 30
        while c.status().trainer_state != pb.FAILED and time.monotonic() < deadline:
            time.sleep(0.05)
        st = c.status()
        assert st.trainer_state == pb.FAILED and "not finite" in st.trainer_message
        with pytest.raises(grpc.RpcError) as err:
            c.save_checkpoint()
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "the trainer failed" in err.value.details()
    assert server.stop() == 0  # SIGTERM after the failure: a clean exit
    # The failing step is neither counted nor saved, the exit wrote nothing, and the good
    # checkpoint is still the latest and still loads.
    assert st.gradient_steps == counters["gradient_steps"]
    assert _latest_meta(ckpt)[0] == name
    again = server_factory(args=["--checkpoint-dir", str(ckpt), *FROZEN])
    with AgentClient(again.address) as c:
        assert c.status().gradient_steps == counters["gradient_steps"]


def test_a_checkpoint_that_would_block_is_refused_at_once_and_training_goes_on(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    server = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with AgentClient(server.address) as c:
        train_a_little(c)
        good = pathlib.Path(c.save_checkpoint().path)
        # A copy whose weights file is a FIFO: reading it would block forever.
        bad = tmp_path / "fifo-ckpt"
        shutil.copytree(good, bad)
        (bad / "weights.ot").unlink()
        os.mkfifo(bad / "weights.ot")
        start = time.monotonic()
        with pytest.raises(grpc.RpcError) as err:
            c.load_checkpoint(str(bad))
        assert time.monotonic() - start < 5
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION
        assert "not a regular file" in err.value.details()
        # A damaged weights file: the error is libtorch's first line, not its C++ stack.
        (bad / "weights.ot").unlink()
        (bad / "weights.ot").write_bytes(b"not a tensor file")
        with pytest.raises(grpc.RpcError) as err:
            c.load_checkpoint(str(bad))
        assert "weights.ot" in err.value.details() and "Exception raised from" not in err.value.details()
        assert len(err.value.details().splitlines()) <= 3, err.value.details()
        # The trainer was never blocked: it saves, and health and status say all is well.
        assert c.save_checkpoint().gradient_steps >= 10
        st = c.status()
        assert st.trainer_state == pb.TRAINING and st.trainer_stalled == "" and c.health() == "SERVING"


def test_what_a_kill_9_costs_is_the_steps_since_the_last_flush(server_factory, tmp_path):
    """Two sessions stream 50-step episodes while the trainer runs; a kill -9 comes when
    each has sent 235 steps (four whole episodes and 35 steps of a fifth). With
    replay.flush_every=10 the restart has everything up to each session's last flush."""
    ckpt = tmp_path / "ckpt"
    args = ["--checkpoint-dir", str(ckpt), "--set", "train.checkpoint_every=5", "--set", "replay.flush_every=10"]
    server = server_factory(args=args)
    space = spaces.Box(-1.0, 1.0, (3,), np.float32)
    act_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
    rng = np.random.default_rng(0)
    with AgentClient(server.address) as c:
        sessions = [c.open_session(space, act_space) for _ in range(2)]
        for t in range(235):
            for s in sessions:
                s.act(rng.uniform(-1, 1, 3).astype(np.float32))
                s.observe(rng.uniform(-1, 1, 3).astype(np.float32), 1.0, False, t % 50 == 49)
        wait_for_gradient_steps(c, 5, timeout=30)
        server.proc.kill()
        server.proc.wait()
    name, counters = _latest_meta(ckpt)
    again = server_factory(args=args + FROZEN)
    with AgentClient(again.address) as c:
        s = c.status()
        # Each session's open episode had 35 steps, 30 of them flushed; o_30 never came,
        # so 29 transitions of each come back, as truncated episodes beside the 8 whole ones.
        assert (s.episodes_stored, s.replay_steps) == (10, 8 * 50 + 2 * 29)
        # Ingested counts what the last record written knew: at most a flush behind.
        assert 470 - 2 * 10 <= s.steps_ingested <= 470
        assert s.gradient_steps == counters["gradient_steps"] and s.trainer_state != pb.FAILED
        assert s.replay_log_error == ""


def test_a_second_server_on_a_run_folder_is_refused_while_the_first_runs(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    first = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with pytest.raises(RuntimeError, match=f"in use by another agent-server \\(pid {first.proc.pid}\\)"):
        server_factory(args=["--checkpoint-dir", str(ckpt), "--folder-wait-s", "0.5"])
    # The default replay folder is locked in its own right, as another server may name it.
    with pytest.raises(RuntimeError, match="in use by another agent-server"):
        server_factory(args=["--replay-dir", str(ckpt / "replay"), "--folder-wait-s", "0"])
    with AgentClient(first.address) as c:
        train_a_little(c)  # the refused starts removed nothing the first one writes
    # A start waits for a server that lets go meanwhile (a sweep run again after Ctrl-C).
    stopping = threading.Timer(1.0, first.stop)
    stopping.start()
    second = server_factory(args=["--checkpoint-dir", str(ckpt), *FROZEN])
    stopping.join()
    assert first.proc.returncode == 0 and second.wait_for("waiting up to 30 s for it to let go", timeout=1)
    with AgentClient(second.address) as c:
        assert c.status().steps_ingested == 200


def test_a_folder_is_free_to_remove_only_once_its_server_has_let_go(server_factory, tmp_path):
    ckpt = tmp_path / "ckpt"
    wait_until_free(ckpt, timeout=0)  # no folder, no lock: free
    server = server_factory(args=["--checkpoint-dir", str(ckpt)])
    with pytest.raises(RuntimeError, match=f"still in use by an agent-server \\(pid {server.proc.pid}\\)"):
        wait_until_free(ckpt, timeout=0.3)
    stopping = threading.Timer(0.5, server.stop)
    stopping.start()
    start = time.monotonic()
    wait_until_free(ckpt, timeout=30)  # the server lets go as the last thing before it exits
    assert time.monotonic() - start >= 0.4
    wait_until_free(ckpt, timeout=0)  # and the wait did not keep the lock itself
    stopping.join()
    assert server.proc.returncode == 0


ORPHANING_PARENT = """
import sys, time
sys.path.insert(0, {tests!r})
import reswm_envs
from helpers import run_episode, wait_for_gradient_steps
from reswm_client import AgentClient, LocalServer

server = LocalServer(preset="tiny", args=("--checkpoint-dir", {ckpt!r}, "--set", "train.checkpoint_every=0"))
server.start()
with AgentClient(server.address) as c:
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    run_episode(c.open_session(env.observation_space, env.action_space), env, seed=0, max_steps=100)
    wait_for_gradient_steps(c, 5, timeout=30)
print(server.proc.pid, flush=True)
time.sleep(300)
"""


def test_a_server_shuts_down_when_the_process_that_started_it_is_killed(server_factory, tmp_path):
    """A SIGKILLed runner leaves its server without a parent: it shuts down as at SIGTERM
    (its final checkpoint is the only one, with checkpoint_every 0) and frees the folder."""
    ckpt = tmp_path / "ckpt"
    script = ORPHANING_PARENT.format(tests=str(pathlib.Path(__file__).parent), ckpt=str(ckpt))
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    server_pid = None
    try:
        server_pid = int(parent.stdout.readline())
        assert not (ckpt / "latest").exists()
        parent.kill()
        parent.wait()
        deadline = time.monotonic() + 30
        while running(server_pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not running(server_pid), "the orphaned server is still running"
    finally:
        parent.kill()
        if server_pid and running(server_pid):
            os.kill(server_pid, signal.SIGKILL)
    final_steps = int((ckpt / "latest").read_text().strip().removeprefix("ckpt-"))
    assert final_steps >= 5
    again = server_factory(args=["--checkpoint-dir", str(ckpt), *FROZEN])
    with AgentClient(again.address) as c:
        assert c.status().gradient_steps == final_steps


def test_a_server_whose_supervisor_died_before_it_started_shuts_down(tmp_path):
    """A runner killed while its server is still loading: the server is handed to init before
    it reads its parent, so only the pid the runner passed (--parent-pid) tells it the
    runner is gone. It shuts down at once, as at SIGTERM."""
    gone = subprocess.Popen(["true"])
    gone.wait()
    ckpt = tmp_path / "ckpt"
    server = subprocess.run([str(default_binary()), "--addr", "127.0.0.1:0", "--preset", "tiny",
                             "--checkpoint-dir", str(ckpt), "--parent-pid", str(gone.pid)],
                            capture_output=True, text=True, timeout=60)
    assert server.returncode == 0, server.stderr
    assert f"(pid {gone.pid}) is gone: shutting down" in server.stderr
    assert "trainer joined; bye" in server.stderr
