"""Atari games through ale-py as ``gymnasium.Env``, with the usual preprocessing:
frame skip 4 (max-pooled over the last two frames), up to 30 no-op starts, 64x64
grayscale uint8 frames of shape (64, 64, 1), sticky actions (p = 0.25, ALE v5).
"""
from __future__ import annotations

import ale_py
import gymnasium as gym
from gymnasium.wrappers import AtariPreprocessing

gym.register_envs(ale_py)


def ale_id(game: str) -> str:
    """``ms_pacman`` → ``ALE/MsPacman-v5``."""
    return "ALE/" + "".join(part.capitalize() for part in game.split("_")) + "-v5"


class AtariEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 15}

    def __init__(
        self,
        game: str,
        *,
        size: int = 64,
        frame_skip: int = 4,
        grayscale: bool = True,
        noop_max: int = 30,
        sticky_actions: float = 0.25,
        terminal_on_life_loss: bool = False,
        max_episode_steps: int | None = None,
        render_mode: str | None = None,
    ):
        try:
            base = gym.make(
                ale_id(game),
                frameskip=1,  # AtariPreprocessing does the skipping (and the max-pool)
                repeat_action_probability=sticky_actions,
                render_mode=render_mode,
                max_episode_steps=None if max_episode_steps is None else max_episode_steps * frame_skip,
            )
        except gym.error.Error as err:
            raise ValueError(f"no Atari game {game!r} ({ale_id(game)}): {err}") from err
        self._env = AtariPreprocessing(
            base,
            noop_max=noop_max,
            frame_skip=frame_skip,
            screen_size=size,
            terminal_on_life_loss=terminal_on_life_loss,
            grayscale_obs=grayscale,
            grayscale_newaxis=True,
        )
        self.game = game
        self.render_mode = render_mode
        self.observation_space = self._env.observation_space
        self.action_space = self._env.action_space

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        return self._env.reset(seed=seed, options=options)

    def step(self, action):
        obs, reward, terminated, truncated, info = self._env.step(int(action))
        return obs, float(reward), terminated, truncated, info

    def get_action_meanings(self) -> list[str]:
        """ALE's names for the actions, in action order (``NOOP``, ``FIRE``, ...)."""
        return self._env.unwrapped.get_action_meanings()

    def render(self):
        return self._env.render()

    def close(self):
        self._env.close()
