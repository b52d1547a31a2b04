"""The envs package: real dm-control and Atari envs behind one entry point."""
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

import reswm_envs


@pytest.mark.parametrize(
    "env_id, kwargs, shape, dtype",
    [
        ("dmc/cartpole-swingup", {}, (64, 64, 3), np.uint8),
        ("dmc/cartpole-swingup", {"obs_type": "state"}, (5,), np.float32),
        ("dmc/walker-walk", {"size": (32, 48)}, (32, 48, 3), np.uint8),
        ("atari/pong", {}, (64, 64, 1), np.uint8),
    ],
)
def test_env_passes_gymnasium_checks(env_id, kwargs, shape, dtype):
    env = reswm_envs.make(env_id, **kwargs)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=3)
    assert obs.shape == shape and obs.dtype == dtype
    assert env.observation_space.contains(obs)
    env.close()


def test_dmc_action_repeat_and_time_limit_truncates():
    env = reswm_envs.make("dmc/cartpole-swingup", action_repeat=4)
    env.reset(seed=0)
    steps, truncated, terminated = 0, False, False
    while not (truncated or terminated):
        _, _, terminated, truncated, _ = env.step(env.action_space.sample())
        steps += 1
    # dm-control's 1000 control steps at action repeat 4; a time limit is a truncation.
    assert steps == 250 and truncated and not terminated


def test_dmc_frames_depend_on_the_state():
    env = reswm_envs.make("dmc/cartpole-swingup")
    first, _ = env.reset(seed=0)
    for _ in range(20):
        obs, *_ = env.step(np.ones(1, np.float32))
    assert np.abs(first.astype(int) - obs.astype(int)).sum() > 0
    again, _ = env.reset(seed=0)
    np.testing.assert_array_equal(first, again)


def test_atari_is_discrete():
    env = reswm_envs.make("atari/ms_pacman")
    assert isinstance(env.action_space, spaces.Discrete) and env.action_space.n == 9
    names = env.unwrapped.get_action_meanings()
    assert len(names) == 9 and names[:2] == ["NOOP", "UP"] and len(set(names)) == 9


def test_unknown_ids_are_refused_clearly():
    with pytest.raises(ValueError, match="unknown env id"):
        reswm_envs.make("mujoco/ant")
    with pytest.raises(ValueError, match="no dm-control task"):
        reswm_envs.make("dmc/cartpole-fly")


# The paper's ten Atari games, and the DMC tasks its tables and ablations name (the six
# standard ones, and hopper-hop and walker-run among the hard ones).
PAPER_ATARI = ["assault", "beam_rider", "berzerk", "carnival", "centipede", "chopper_command", "name_this_game",
               "phoenix", "space_invaders", "time_pilot"]
PAPER_DMC = ["cartpole-swingup", "reacher-easy", "cheetah-run", "walker-walk", "finger-spin", "ball_in_cup-catch",
             "hopper-hop", "walker-run"]


@pytest.mark.parametrize("env_id", [f"atari/{g}" for g in PAPER_ATARI] + [f"dmc/{t}" for t in PAPER_DMC])
def test_every_env_of_the_paper_constructs_and_steps(env_id):
    env = reswm_envs.make(env_id)
    obs, _ = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    for _ in range(5):
        obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and np.isfinite(reward)
        if terminated or truncated:
            break
    env.close()


@pytest.mark.parametrize("kind", ["shapes", "noise", "colors", "images"])
def test_a_distracting_background_moves_and_leaves_the_body_untouched(kind):
    from reswm_envs.backgrounds import background_mask

    env = reswm_envs.make("dmc/walker-walk", background=kind)
    check_env(env, skip_render_check=True)
    obs, _ = env.reset(seed=1)
    physics = env._env.physics
    frames, masks = [], []
    for _ in range(3):
        obs, *_ = env.step(np.zeros(env.action_space.shape, np.float32))
        plain = physics.render(*env.size, camera_id=env.camera, render_flag_overrides=env._flags)
        mask = background_mask(physics, env.size, env.camera)
        assert 0 < mask.mean() < 1
        # The body is the plain render's, pixel for pixel; the sky and the floor are not.
        np.testing.assert_array_equal(obs[~mask], plain[~mask])
        assert (obs[mask] != plain[mask]).any()
        frames.append(obs)
        masks.append(mask)
    both = masks[1] & masks[2]
    assert (frames[1][both] != frames[2][both]).any(), "the background moves from step to step"
    # Each episode gets a background of its own.
    first, _ = env.reset(seed=2)
    second, _ = env.reset(seed=3)
    m = background_mask(physics, env.size, env.camera)
    assert (first[m] != second[m]).any()
