"""The driver alone: the act → step → observe loop every runner, benchmark and test uses."""
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.wrappers import TimeLimit

from reswm_client.driver import Driver, RandomAgent


class Countdown(gym.Env):
    """Observation = steps left; the episode terminates when it reaches 0; reward 1 per step."""

    observation_space = spaces.Box(0, 100, (1,), np.float32)
    action_space = spaces.Discrete(2)

    def __init__(self, length=5):
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.left = self.length
        return np.array([self.left], np.float32), {}

    def step(self, action):
        self.left -= 1
        return np.array([self.left], np.float32), 1.0, self.left == 0, False, {}


class Recorder:
    """An agent that acts 1 and keeps every call it got."""

    def __init__(self):
        self.calls = []

    def act(self, obs):
        self.calls.append(("act", float(obs[0])))
        return 1

    def observe(self, obs, reward, terminated, truncated):
        self.calls.append(("observe", float(obs[0]), reward, terminated, truncated))


def test_act_step_observe_alternate_and_episodes_restart():
    agent = Recorder()
    driver = Driver(Countdown(3), agent)
    steps, episodes = [], []
    driver.on_step(steps.append)
    driver.on_episode(episodes.append)
    driver.reset(seed=0)
    driver(episodes=2)
    assert agent.calls == [
        ("act", 3.0), ("observe", 2.0, 1.0, False, False),
        ("act", 2.0), ("observe", 1.0, 1.0, False, False),
        ("act", 1.0), ("observe", 0.0, 1.0, True, False),
        ("act", 3.0), ("observe", 2.0, 1.0, False, False),
        ("act", 2.0), ("observe", 1.0, 1.0, False, False),
        ("act", 1.0), ("observe", 0.0, 1.0, True, False),
    ]
    assert [s.t for s in steps] == [1, 2, 3, 1, 2, 3]
    assert [(e.ret, e.length, e.index) for e in episodes] == [(3.0, 3, 0), (3.0, 3, 1)]
    assert (driver.steps, driver.episodes) == (6, 2)


def test_a_run_stops_at_its_budget_and_goes_on_where_it_was():
    agent = Recorder()
    driver = Driver(Countdown(5), agent)
    episodes = []
    driver.on_episode(episodes.append)
    driver(steps=3)
    assert agent.calls[-1] == ("observe", 2.0, 1.0, False, False) and not episodes
    driver(steps=4)  # the episode goes on: two more steps end it, two start the next
    assert [e.length for e in episodes] == [5]
    assert agent.calls[-2] == ("act", 4.0)
    # Whichever budget comes first ends the call.
    driver(steps=100, episodes=1)
    assert driver.steps == 10 and len(episodes) == 2
    with pytest.raises(ValueError):
        driver()


def test_a_time_limit_reaches_the_agent_as_truncated():
    agent = Recorder()
    driver = Driver(TimeLimit(Countdown(50), 4), agent)
    episodes = []
    driver.on_episode(episodes.append)
    driver(episodes=1)
    assert agent.calls[-1] == ("observe", 46.0, 1.0, False, True)
    assert episodes[0].length == 4


def test_random_agent_is_seeded():
    env = Countdown(4)
    runs = []
    for _ in range(2):
        driver = Driver(env, RandomAgent(spaces.Discrete(5), seed=3))
        runs.append([])
        driver.on_step(lambda s: runs[-1].append(s.action))
        driver(steps=8)
    assert runs[0] == runs[1] and len(set(runs[0])) > 1
