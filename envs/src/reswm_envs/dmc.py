"""DeepMind Control Suite tasks as ``gymnasium.Env``.

Observations are rendered frames (``obs_type="pixels"``, 64x64x3 uint8 by default)
or the flattened proprioceptive state (``obs_type="state"``, float32). Actions are the
task's own bounded box. An episode that reaches the suite's time limit is
*truncated*; one whose final discount is 0 is *terminated*. ``background=`` one of
``reswm_envs.backgrounds.KINDS`` paints a moving distraction behind the body.
"""
from __future__ import annotations

import os

# dm_control picks its GL backend at import time; headless EGL (Mesa's llvmpipe on CPU).
os.environ.setdefault("MUJOCO_GL", "egl")

import gymnasium as gym
import numpy as np
from gymnasium import spaces

# Shadows, reflections and multisampling cost ~9x the render time at 64x64 on CPU
# and carry nothing a 64x64 agent can use.
FAST_RENDER_FLAGS = {"shadow": False, "reflection": False}


class DMCEnv(gym.Env):
    metadata = {"render_modes": ["rgb_array"], "render_fps": 50}

    def __init__(
        self,
        domain: str,
        task: str,
        *,
        obs_type: str = "pixels",
        size: tuple[int, int] = (64, 64),
        camera: int | None = None,
        action_repeat: int = 2,
        fast_render: bool = True,
        render_mode: str | None = None,
        seed: int | None = None,
        background: str | None = None,
    ):
        from dm_control import suite

        from reswm_envs.backgrounds import Background

        if obs_type not in ("pixels", "state"):
            raise ValueError(f"obs_type must be 'pixels' or 'state', got {obs_type!r}")
        if action_repeat < 1:
            raise ValueError(f"action_repeat must be >= 1, got {action_repeat}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        if (domain, task) not in suite.ALL_TASKS:
            raise ValueError(f"no dm-control task {domain}-{task}")
        self._env = suite.load(domain, task, task_kwargs={"random": seed})
        self.domain, self.task = domain, task
        self.obs_type = obs_type
        self.size = tuple(size)
        # quadruped's default view is far away; camera 2 is the one control papers use.
        self.camera = camera if camera is not None else (2 if domain == "quadruped" else 0)
        self.action_repeat = action_repeat
        self.render_mode = render_mode
        self._flags = FAST_RENDER_FLAGS if fast_render else None
        if fast_render:
            self._env.physics.model.vis.quality.offsamples = 0
        if background is not None and obs_type != "pixels":
            raise ValueError("a background needs obs_type='pixels'")
        self._background = Background(background, self.size) if background is not None else None

        spec = self._env.action_spec()
        self.action_space = spaces.Box(
            spec.minimum.astype(np.float32), spec.maximum.astype(np.float32), dtype=np.float32
        )
        if obs_type == "pixels":
            self.observation_space = spaces.Box(0, 255, (*self.size, 3), dtype=np.uint8)
        else:
            dim = sum(int(np.prod(v.shape)) for v in self._env.observation_spec().values())
            self.observation_space = spaces.Box(-np.inf, np.inf, (dim,), dtype=np.float32)

    def _render(self) -> np.ndarray:
        frame = self._env.physics.render(
            *self.size, camera_id=self.camera, render_flag_overrides=self._flags
        )
        return np.ascontiguousarray(frame, dtype=np.uint8)

    def _obs(self, time_step) -> np.ndarray:
        if self.obs_type == "pixels":
            frame = self._render()
            if self._background is not None:
                from reswm_envs.backgrounds import background_mask

                mask = background_mask(self._env.physics, self.size, self.camera)
                frame[mask] = self._background.frame()[mask]
            return frame
        parts = [np.asarray(v, dtype=np.float32).ravel() for v in time_step.observation.values()]
        return np.concatenate(parts)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        super().reset(seed=seed)
        if seed is not None:
            self._env.task.random.seed(seed)
        if self._background is not None:  # a new picture and path every episode
            self._background.reset(self.np_random)
        time_step = self._env.reset()
        return self._obs(time_step), {}

    def step(self, action):
        action = np.asarray(action, dtype=np.float32)
        if action.shape != self.action_space.shape:
            raise ValueError(f"action shape must be {self.action_space.shape}, got {action.shape}")
        action = np.clip(action, self.action_space.low, self.action_space.high)
        reward = 0.0
        for _ in range(self.action_repeat):
            time_step = self._env.step(action)
            reward += time_step.reward or 0.0
            if time_step.last():
                break
        terminated = bool(time_step.last() and time_step.discount == 0.0)
        truncated = bool(time_step.last() and not terminated)
        return self._obs(time_step), float(reward), terminated, truncated, {}

    def render(self):
        if self.render_mode == "rgb_array":
            return self._render()
        return None

    def close(self):
        self._env.close()
