"""The world-model agent against the real server: at the tiny size it learns two small tasks
within a minute, one with continuous actions and one with discrete (Atari's kind)."""
import subprocess

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from helpers import episode_returns
from reswm_client import AgentClient
from reswm_client.server import default_binary


class Follow(gym.Env):
    """A target x in [-1, 1] drifts as a random walk; the reward is 1 - |a - x| / 2. The
    observation is [x, a_{t-1}]: what the last action was is in view, as a body's pose is in
    a frame, so a model conditioned on δa alone can know a_t. Acting at random earns ~2/3 a step."""

    def __init__(self, steps=20):
        self.observation_space = spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.steps = steps

    def _obs(self):
        return np.array([self.x, self.prev], np.float32)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x, self.prev = 0, float(self.np_random.uniform(-1, 1)), 0.0
        return self._obs(), {}

    def step(self, action):
        self.prev = float(np.asarray(action).reshape(-1)[0])
        reward = 1 - abs(self.prev - self.x) / 2
        self.t += 1
        self.x = float(np.clip(self.x + self.np_random.normal(0, 0.3), -1, 1))
        return self._obs(), reward, False, self.t >= self.steps, {}


class Match(gym.Env):
    """A target among n drawn afresh every step; the reward is 1 when the action is the
    target. The observation is [onehot(target), onehot(a_{t-1})]. At random: 1/n a step."""

    def __init__(self, n=3, steps=20):
        self.n, self.steps = n, steps
        self.observation_space = spaces.Box(0.0, 1.0, (2 * n,), np.float32)
        self.action_space = spaces.Discrete(n)

    def _obs(self):
        obs = np.zeros(2 * self.n, np.float32)
        obs[self.target] = 1.0
        if self.prev is not None:
            obs[self.n + self.prev] = 1.0
        return obs

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.prev = 0, None
        self.target = int(self.np_random.integers(self.n))
        return self._obs(), {}

    def step(self, action):
        self.prev = int(action)
        reward = float(self.prev == self.target)
        self.t += 1
        self.target = int(self.np_random.integers(self.n))
        return self._obs(), reward, False, self.t >= self.steps, {}


class Hold(gym.Env):
    """A target among n that persists (redrawn with probability 0.2 a step); the reward is 1
    when the action is the target. The observation is onehot(target) alone: unlike Match, the
    last action is not in view, so the model must know it from its own inputs."""

    def __init__(self, n=3, steps=20):
        self.n, self.steps = n, steps
        self.observation_space = spaces.Box(0.0, 1.0, (n,), np.float32)
        self.action_space = spaces.Discrete(n)

    def _obs(self):
        obs = np.zeros(self.n, np.float32)
        obs[self.target] = 1.0
        return obs

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        self.target = int(self.np_random.integers(self.n))
        return self._obs(), {}

    def step(self, action):
        reward = float(int(action) == self.target)
        self.t += 1
        if self.np_random.random() < 0.2:
            self.target = int(self.np_random.integers(self.n))
        return self._obs(), reward, False, self.t >= self.steps, {}


@pytest.mark.parametrize("env", [Follow, Match, Hold])
def test_the_toy_tasks_are_gymnasium_envs(env):
    check_env(env(), skip_render_check=True)


def held(env, action, episodes, seed):
    """Returns of holding one action throughout: on Follow, holding 0 beats acting at random
    (the target is near the middle more often than a random action is near it)."""
    out = []
    for i in range(episodes):
        env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            _, reward, terminated, truncated, _ = env.step(action)
            total, done = total + reward, terminated or truncated
        out.append(total)
    return out


def action_values(ckpt):
    """The first row of ``action-values`` on a checkpoint dir, by column name."""
    binary = default_binary().with_name("action-values")
    out = subprocess.run([str(binary), "--checkpoint", str(ckpt)], check=True, capture_output=True, text=True).stdout
    head, _, row = [line.strip("|").split("|") for line in out.splitlines()[:3]]
    return {k.strip(): float(v) for k, v in zip(head, row, strict=True)}


@pytest.mark.parametrize("env,variant", [(Follow, "full"), (Match, "full"), (Match, "absolute"), (Match, "plain")])
def test_the_world_model_agent_improves_its_return(server_factory, tmp_path, env, variant):
    # Train ratio 32 (4x the tiny preset's): ~2500 gradient steps in 150 episodes.
    server = server_factory(args=["--variant", variant, "--set", "train.train_ratio=32",
                                  "--set", "train.prefill_steps=200", "--checkpoint-dir", str(tmp_path / "ckpt")])
    env = env()
    with AgentClient(server.address, timeout=30) as c:
        trained = episode_returns(c, env, 150, eval=False, seed=0, wait=True)
        final = episode_returns(c, env, 10, eval=True, seed=1)
        st = c.status()
        c.save_checkpoint()
    # The bar: the better of the prefill's random actions (the first 10 episodes) and holding
    # one action, 0 (on Follow the middle, which an untrained actor's mode can come near).
    # README, Learning: how far above it the trained agent ends, and that with the actor's
    # learning rate at 0 it stays below.
    hold = np.zeros(1, np.float32) if isinstance(env, Follow) else 0
    bar = max(np.mean(trained[:10]), np.mean(held(env, hold, 10, seed=1)))
    assert st.gradient_steps > 2000
    margin = 1.5 if isinstance(env, Follow) else 3.0
    assert np.mean(final) > bar + margin, (type(env).__name__, variant, bar, np.mean(final), dict(st.losses))
    assert (st.losses["actor/regularizer"] > 0) == (variant == "full")
    if isinstance(env, Match):
        # What the model says the actions are worth (the action-values command): the target's
        # reward makes them differ by more than one rollout's noise, and the actor favours the best;
        # a_{t-1} is in Match's observation, so the first action moves the imagined state (by
        # prior standard deviations; on Hold, whose observation no action changes, ~0.03).
        v = action_values(tmp_path / "ckpt")
        # (README, Learning: the values measured; an untrained actor gives each action 1/3.)
        assert v["range"] > v["noise"] and v["gain"] > 0.05 and v["π(best)"] > v["π(worst)"] + 0.3, v
        assert v["state, step 1"] > 0.3, v


def test_a_held_discrete_action_is_plain_to_the_model_only_beside_the_last_action(server_factory, tmp_path):
    """`full`'s discrete transition input is the change onehot(a_t) − onehot(a_{t−1}): a held
    action reads as 0 whichever it is. With `model.transition_prev_action` the model also sees
    a_{t−1}; on Hold, where holding is right and the last action is not in view, the model's
    values of the actions then lie further apart (README, Atari: why this matters there)."""
    values = {}
    for prev in ("false", "true"):
        server = server_factory(args=["--set", "train.train_ratio=32", "--set", "train.prefill_steps=200",
                                      "--set", f"model.transition_prev_action={prev}",
                                      "--checkpoint-dir", str(tmp_path / prev)])
        with AgentClient(server.address, timeout=30) as c:
            episode_returns(c, Hold(), 150, eval=False, seed=0, wait=True)
            c.save_checkpoint()
        server.stop()
        values[prev] = action_values(tmp_path / prev)
    assert values["true"]["range"] > 1.5 * values["false"]["range"], values
