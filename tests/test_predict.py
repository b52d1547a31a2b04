"""Predict: the world model's open-loop prediction over an episode a client sends back."""
import threading
import time

import grpc
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from helpers import wait_for_gradient_steps
from reswm_client import AgentClient
from reswm_client import predict as openl


class Slider(gym.Env):
    """A bright bar on a 32x32 frame that the action moves left or right: what comes next
    follows from the frame and the action, so a model can learn to predict it."""

    observation_space = spaces.Box(0, 255, (32, 32, 3), np.uint8)
    action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.x, self.t = float(self.np_random.uniform(6, 26)), 0
        return self._frame(), {}

    def _frame(self):
        frame = np.zeros((32, 32, 3), np.uint8)
        c = int(round(self.x))
        frame[:, max(c - 2, 0):c + 2] = (250, 200, 60)
        return frame

    def step(self, action):
        self.x = float(np.clip(self.x + 3.0 * float(np.asarray(action).ravel()[0]), 2, 29))
        self.t += 1
        return self._frame(), -abs(self.x - 16) / 16, False, self.t == 25, {}


def play(c, env, episodes, seed):
    agent = c.open_session(env.observation_space, env.action_space)
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        while True:
            obs, r, term, trunc, _ = env.step(agent.act(obs))
            agent.observe(obs, r, term, trunc)
            if term or trunc:
                break
    agent.close()


def test_frames_of_the_right_shape_whose_error_falls_as_the_model_trains(server_factory):
    server = server_factory(args=["--set", "train.prefill_steps=100", "--set", "train.train_ratio=64"])
    env = Slider()
    with AgentClient(server.address, timeout=60) as c:
        play(c, env, 1, seed=0)
        seen, taken = openl.record(c, env, 20, seed=99)
        model, errors, version = c.predict(seen, taken, context=5)
        assert model.shape == (20, 32, 32, 3) and model.dtype == np.uint8 and errors.shape == (20,)
        assert version == 0 and np.all(errors > 0)
        before = errors.mean()
        # The same episode, predicted again by the same weights: the same frames.
        again, _, _ = c.predict(seen, taken, context=5)
        assert np.array_equal(model, again)
        for k in range(40):
            play(c, env, 2, seed=10 + 2 * k)
            if c.status().gradient_steps >= 300:
                break
        st = wait_for_gradient_steps(c, 300, timeout=120)
        assert st.gradient_steps >= 300
        model, errors, version = c.predict(seen, taken, context=5)
        assert version > 0
        # Observed and imagined steps alike are predicted far better than by the untrained model.
        assert errors[:5].mean() < 0.5 * before and errors[5:].mean() < 0.5 * before, (before, errors)


def test_a_long_prediction_holds_up_no_act_and_a_third_one_meanwhile_is_refused(server_factory):
    """Predict runs on a thread of its own: Acts of another session are answered while a
    1000-step prediction is computed (on the acting thread each waited for all of it), and
    with one computing and one waiting, a third gets RESOURCE_EXHAUSTED, not a queue."""
    server = server_factory(args=["--set", "train.train_ratio=0"])
    env = Slider()
    with AgentClient(server.address, timeout=60) as c:
        seen, taken = openl.record(c, env, 2, seed=0)
        frames, actions = seen[:1] * 1000, taken[:1] * 999
        session = c.open_session(env.observation_space, env.action_space)
        obs, _ = env.reset(seed=1)
        results = []

        def predict():
            try:
                results.append(c.predict(frames, actions, context=10)[1])
            except grpc.RpcError as e:
                results.append(e)

        first = threading.Thread(target=predict)
        start = time.monotonic()
        first.start()
        time.sleep(0.1)
        late = [threading.Thread(target=predict) for _ in range(2)]
        for t in late:
            t.start()
        latencies = []
        while first.is_alive():
            t0 = time.monotonic()
            action = session.act(obs)
            latencies.append(time.monotonic() - t0)
            obs, r, term, trunc, _ = env.step(action)
            session.observe(obs, r, term, trunc)
            if term or trunc:
                obs, _ = env.reset()
        took = time.monotonic() - start
        for t in late:
            t.join()
    assert took > 0.3, f"the prediction took {took:.2f} s: too short to tell"
    assert len(latencies) >= 5 and max(latencies) < took / 3, (took, latencies)
    refused = [r for r in results if isinstance(r, grpc.RpcError)]
    assert len(results) == 3 and len(refused) == 1, results
    assert refused[0].code() == grpc.StatusCode.RESOURCE_EXHAUSTED and "one Predict at a time" in refused[0].details()
    done = [r for r in results if not isinstance(r, grpc.RpcError)]
    assert all(e.shape == (1000,) for e in done) and np.array_equal(done[0], done[1])


def test_bad_predict_requests_get_clear_errors(server_factory):
    server = server_factory()
    env = Slider()
    with AgentClient(server.address, timeout=30) as c:
        with pytest.raises(grpc.RpcError) as err:
            c.predict([env.reset(seed=0)[0]], [], context=1)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "open a session" in err.value.details()
        seen, taken = openl.record(c, env, 6, seed=0)
        for args, words in [((seen, taken, 0), "context must be 1 to 6"),
                            ((seen, taken[:-1], 2), "need the 5 actions"),
                            ((seen[:1] * 1001, [taken[0]] * 1000, 2), "1 to 1000 observations"),
                            (([s[:16] for s in seen], taken, 2), "observations[0]: observation shape")]:
            with pytest.raises(grpc.RpcError) as err:
                c.predict(*args)
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT and words in err.value.details(), words
        assert c.predict(seen, taken, 6)[0].shape == (6, 32, 32, 3)  # all observed: fine


def test_the_plug_in_agents_say_they_cannot_predict(server_factory):
    server = server_factory(args=["--agent", "rad"])
    env = Slider()
    with AgentClient(server.address, timeout=30) as c:
        seen, taken = openl.record(c, env, 4, seed=0)
        with pytest.raises(grpc.RpcError) as err:
            c.predict(seen, taken, 2)
        assert err.value.code() == grpc.StatusCode.FAILED_PRECONDITION and "no observation model" in err.value.details()


def test_the_predict_command_draws_vectors_as_curves(server, tmp_path):
    out = tmp_path / "openl.png"
    assert openl.main(["--server", server.address, "--env", "CartPole-v1", "--steps", "12", "--context", "3",
                       "--out", str(out)]) == 0
    from PIL import Image

    assert Image.open(out).size[0] > 300
