"""Many envs from one process: one ``Act`` and one ``Observe`` call per step for all of them.

    envs = make_vector_env("dmc/cartpole-swingup", 8, {"obs_type": "state"})
    driver = VectorDriver(envs, client)      # one server session per env
    driver.on_episode(lambda ep: ...)        # ep.env says whose episode it was
    driver.reset(seed=0)                     # env k gets seed 0 + k
    driver(steps=10_000)                     # env steps summed over the envs

The envs autoreset in gymnasium's same-step mode: the step that ends an episode returns
the next episode's first observation and puts the final one in ``info["final_obs"]``,
which is what goes to ``Observe``. So every action the server chooses is stepped and every
episode reaches replay whole, ended where its env ended it. ``async`` steps each env in a
subprocess of its own (pixels, where rendering is the cost); ``sync`` steps them in turn in
this process (cheap vector observations, where a subprocess's IPC costs more than the step).
"""
from __future__ import annotations

import functools
from dataclasses import dataclass

import grpc
import gymnasium as gym
import numpy as np

from reswm_client.client import AgentClient, Session, _dropped
from reswm_client.driver import Callbacks, Episode
from reswm_envs import make_env

MODES = ("sync", "async")


def make_vector_env(env_id: str, n: int, env_args: dict | None = None, mode: str = "async") -> gym.vector.VectorEnv:
    """``n`` copies of ``make_env(env_id, **env_args)``, autoresetting in the same step."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    fns = [functools.partial(make_env, env_id, **(env_args or {})) for _ in range(n)]
    same_step = gym.vector.AutoresetMode.SAME_STEP
    if mode == "sync":
        return gym.vector.SyncVectorEnv(fns, autoreset_mode=same_step)
    # forkserver: a subprocess must not inherit this process's gRPC channels or GL contexts.
    return gym.vector.AsyncVectorEnv(fns, autoreset_mode=same_step, context="forkserver")


def default_mode(env_id: str, env_args: dict) -> str:
    """async where the envs render frames, sync where they give vector observations."""
    family = env_id.split("/", 1)[0]
    pixels = family == "atari" or (family == "dmc" and env_args.get("obs_type", "pixels") == "pixels")
    return "async" if pixels else "sync"


@dataclass(frozen=True)
class VectorStep:
    """One step of all envs: what each was given and answered (arrays over the envs)."""

    actions: np.ndarray
    rewards: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    policy_version: int

    @property
    def n(self) -> int:
        """Env steps this record covers: one per env."""
        return len(self.rewards)


class VectorDriver(Callbacks):
    """The act → step → observe loop of ``Driver`` over a ``gymnasium.vector.VectorEnv``;
    ``on_step`` callbacks get a ``VectorStep``."""

    def __init__(self, envs: gym.vector.VectorEnv, client: AgentClient, eval: bool = False):
        if envs.metadata.get("autoreset_mode") != gym.vector.AutoresetMode.SAME_STEP:
            raise ValueError("VectorDriver needs autoreset_mode=SAME_STEP (make_vector_env builds that)")
        self.envs = envs
        self.client = client
        self.n = envs.num_envs
        super().__init__()
        self.sessions: list[Session] = [
            client.open_session(envs.single_observation_space, envs.single_action_space, eval=eval)
            for _ in range(self.n)
        ]
        self._obs = None
        self._ret = np.zeros(self.n)
        self._t = np.zeros(self.n, dtype=np.int64)
        self.steps = 0  # env steps, summed over the envs
        self.episodes = 0

    def reset(self, seed: int | None = None) -> None:
        """Starts a new episode in every env (env k seeded ``seed + k``). Episodes in
        progress on the server are ended there as truncated first."""
        if self._obs is not None:
            self._reopen()
        self._obs, _ = self.envs.reset(seed=seed)
        self._ret[:] = 0.0
        self._t[:] = 0

    def _act(self) -> list:
        batch = list(zip(self.sessions, self._obs, strict=True))
        try:
            return self.client.act_many(batch)
        except grpc.RpcError as err:
            if not _dropped(err):
                raise
            self._recover(err.details())
            return self.client.act_many(list(zip(self.sessions, self._obs, strict=True)))

    def _observe(self, items: list) -> None:
        try:
            self.client.observe_many(items)
        except grpc.RpcError as err:
            if not _dropped(err):
                raise
            self._recover(err.details())  # the server no longer holds this step

    def _recover(self, why: str) -> None:
        """Session.act's recovery, for all at once. The call names one dropped session;
        the others may still be open there, and are closed (their episodes stored) rather
        than left for the server to reclaim."""
        for session in self.sessions:
            session.close()
            session._reopen(why)

    def _reopen(self) -> None:
        for session in self.sessions:
            session.close()
            session.reopen()

    def __call__(self, steps: int | None = None, episodes: int | None = None) -> None:
        """Steps all envs together until at least ``steps`` more env steps (a multiple of
        the env count) or ``episodes`` more episode ends, whichever comes first."""
        if steps is None and episodes is None:
            raise ValueError("give steps, episodes or both")
        if self._obs is None:
            self.reset()
        step = episode = 0
        while (steps is None or step < steps) and (episodes is None or episode < episodes):
            actions = self._act()
            if isinstance(self.envs.single_action_space, gym.spaces.Discrete):
                env_actions = np.array([a.env_action for a in actions], dtype=np.int64)
            else:
                env_actions = np.stack([a.env_action for a in actions])
            obs, rewards, terminated, truncated, info = self.envs.step(env_actions)
            done = terminated | truncated
            final = info.get("final_obs") if done.any() else None
            self._observe([
                (s, final[i] if done[i] else obs[i], rewards[i], terminated[i], truncated[i])
                for i, s in enumerate(self.sessions)
            ])
            self._ret += rewards
            self._t += 1
            step += self.n
            self.steps += self.n
            record = VectorStep(env_actions, rewards, terminated, truncated, actions[0].policy_version)
            for fn in self._on_step:
                fn(record)
            for i in np.flatnonzero(done):
                ended = Episode(float(self._ret[i]), int(self._t[i]), self.episodes, env=int(i))
                self.episodes += 1
                episode += 1
                self._ret[i], self._t[i] = 0.0, 0
                for fn in self._on_episode:
                    fn(ended)
            self._obs = obs

    @property
    def episode_steps(self) -> np.ndarray:
        """Steps each env is into its episode. Closing a session stores its episode up to
        its last complete transition: one step short, and nothing for a 1-step one."""
        return self._t.copy()

    def close(self) -> None:
        """Closes the sessions: an unfinished episode is stored as truncated. (The envs are
        the caller's, as a ``Driver``'s env is.)"""
        for session in self.sessions:
            session.close()
