"""TensorBoard event files from the server (--logdir), read back with tensorboard's own reader."""
import gymnasium as gym
import numpy as np
from gymnasium import spaces
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from helpers import wait_for_gradient_steps
from reswm_client import AgentClient
from reswm_client.driver import Driver
from reswm_client.metrics import control_metrics


class Ramp(gym.Env):
    """A 2-dim box action; reward t at step t; episodes of ``length`` steps."""

    observation_space = spaces.Box(-10, 10, (3,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, length=12):
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        return self.np_random.normal(size=3).astype(np.float32), {}

    def step(self, action):
        self.t += 1
        obs = self.np_random.normal(size=3).astype(np.float32)
        return obs, float(self.t), False, self.t == self.length, {}


def scalars(logdir):
    acc = EventAccumulator(str(logdir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [(e.step, e.value) for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def test_losses_rates_latency_and_every_episode_reach_tensorboard(server_factory, tmp_path):
    logdir = tmp_path / "tb"
    server = server_factory(args=["--logdir", str(logdir), "--log-every-s", "0.3"])
    env = Ramp()
    with AgentClient(server.address, timeout=30) as c:
        agent = c.open_session(env.observation_space, env.action_space)
        driver = Driver(env, agent)
        episodes, actions, steps = [], [], []
        driver.on_step(lambda s: actions.append(agent.last.action))

        @driver.on_episode
        def keep(ep):
            episodes.append((ep.ret, ep.length, control_metrics(np.array(actions))))
            actions.clear()
            steps.append(c.status().steps_ingested)

        driver.reset(seed=0)
        driver(episodes=10)
        wait_for_gradient_steps(c, 5)
        driver(episodes=2)
        agent.close()
    server.stop()  # the last write comes at the stop
    got = scalars(logdir)
    assert {"loss/wm/kl", "loss/actor/regularizer", "train/ratio", "train/gradient_steps_per_s",
            "act/latency_ms_p50", "act/latency_ms_p99", "replay/steps", "episode/return"} <= set(got), sorted(got)
    assert any(t.startswith("time/") for t in got) and not any(t.startswith("loss/time/") for t in got)
    # Every episode, in order, with what the client saw: its return, its length, and the
    # control metrics of the a_t the server chose (one step short: the last action's
    # transition is the final one, as the client records it too).
    assert [v for _, v in got["episode/return"]] == [float(r) for r, _, _ in episodes]
    assert [v for _, v in got["episode/length"]] == [n for _, n, _ in episodes]
    assert [s for s, _ in got["episode/return"]] == steps
    for key in ("mean_abs_change", "smoothness", "energy"):
        np.testing.assert_allclose([v for _, v in got[f"episode/{key}"]], [m[key] for _, _, m in episodes],
                                   rtol=1e-5, atol=1e-6)
    assert all(np.isfinite(v) for _, v in got["loss/wm/kl"]) and got["train/gradient_steps"][-1][1] >= 5
    assert all(0 < v < 1000 for _, v in got["act/latency_ms_p99"])
    assert got["replay/steps"][-1] == (12 * 12, 12 * 12)
