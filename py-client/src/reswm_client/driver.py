"""The one act → step → observe loop, with callbacks (as dreamerv3's ``Driver``).

    driver = Driver(env, agent)              # agent: a Session, RandomAgent, ...
    driver.on_step(lambda step: ...)         # after every env step
    driver.on_episode(lambda ep: ...)        # at every episode's end
    driver.reset(seed=0)
    driver(steps=1000)                       # or episodes=3; call again to go on

An agent has ``act(obs) -> env action`` and ``observe(obs, reward, terminated,
truncated)``; a server ``Session`` is one. The driver keeps the env's state between
calls, so a run can stop for an evaluation and go on where it was. Time limits come from
the env (gymnasium's ``TimeLimit``): the ``truncated`` it returns is what the agent is told.
"""
from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol


class Agent(Protocol):
    def act(self, obs): ...

    def observe(self, obs, reward: float, terminated: bool, truncated: bool): ...


@dataclass(frozen=True)
class Step:
    """One env step: the action taken and what the env answered."""

    action: Any
    obs: Any  # the observation after the step
    reward: float
    terminated: bool
    truncated: bool
    info: dict
    t: int  # steps into the episode, this one included

    @property
    def n(self) -> int:
        """Env steps this record covers (a ``VectorStep``'s: one per env)."""
        return 1


@dataclass(frozen=True)
class Episode:
    """A finished episode."""

    ret: float
    length: int
    index: int  # episodes this driver finished before it
    env: int = 0  # which of a vector driver's envs it ran in


class RandomAgent:
    """Uniform random actions: the floor a learning curve must rise above."""

    def __init__(self, action_space, seed: int | None = None):
        self.action_space = action_space
        self.action_space.seed(seed)

    def act(self, obs):
        return self.action_space.sample()

    def observe(self, obs, reward, terminated, truncated):
        return None


class ConstantAgent:
    """The same action at every step: with random actions, a scripted floor (reswm_client.floors)."""

    def __init__(self, action):
        self.action = action

    def act(self, obs):
        return self.action

    def observe(self, obs, reward, terminated, truncated):
        return None


def play(env, agent: Agent, seeds: list[int]) -> list[Episode]:
    """One episode from each env seed, in order: the same starts for every agent given them."""
    driver = Driver(env, agent)
    episodes: list[Episode] = []
    driver.on_episode(episodes.append)
    for seed in seeds:
        driver.reset(seed=seed)
        driver(episodes=1)
    return episodes


class Callbacks:
    """``on_step`` / ``on_episode`` registration, shared by the drivers."""

    def __init__(self):
        self._on_step: list[Callable] = []
        self._on_episode: list[Callable[[Episode], None]] = []

    def on_step(self, fn: Callable) -> Callable:
        self._on_step.append(fn)
        return fn

    def on_episode(self, fn: Callable[[Episode], None]) -> Callable[[Episode], None]:
        self._on_episode.append(fn)
        return fn


class Driver(Callbacks):
    def __init__(self, env, agent: Agent):
        super().__init__()
        self.env = env
        self.agent = agent
        self._obs = None  # what the next act sees; None until reset
        self._ret = 0.0
        self._t = 0
        self.steps = 0  # env steps this driver took
        self.episodes = 0  # episodes it finished

    def reset(self, seed: int | None = None) -> None:
        """Starts a new episode (an unfinished one is abandoned)."""
        self._obs, _ = self.env.reset(seed=seed)
        self._ret, self._t = 0.0, 0

    def __call__(self, steps: int | None = None, episodes: int | None = None) -> None:
        """Steps until ``steps`` more env steps or ``episodes`` more episode ends, whichever
        comes first (at least one of them must be given)."""
        if steps is None and episodes is None:
            raise ValueError("give steps, episodes or both")
        if self._obs is None:
            self.reset()
        step = episode = 0
        while (steps is None or step < steps) and (episodes is None or episode < episodes):
            action = self.agent.act(self._obs)
            obs, reward, terminated, truncated, info = self.env.step(action)
            self.agent.observe(obs, reward, terminated, truncated)
            self._ret += float(reward)
            self._t += 1
            step += 1
            self.steps += 1
            record = Step(action, obs, float(reward), bool(terminated), bool(truncated), info, self._t)
            for fn in self._on_step:
                fn(record)
            if terminated or truncated:
                done = Episode(self._ret, self._t, self.episodes)
                self.episodes += 1
                episode += 1
                for fn in self._on_episode:
                    fn(done)
                self.reset()
            else:
                self._obs = obs
