"""The model-free plug-in agents (sac, rad, deepmdp), without and with the ResWM module,
against the real server: each learns a small pixel task within seconds at the tiny size."""
import tomllib

import grpc
import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces
from gymnasium.utils.env_checker import check_env

from helpers import episode_returns
from reswm_client import AgentClient


class Brightness(gym.Env):
    """Every pixel shows one grey level x in [-1, 1], which drifts as a random walk; the
    reward is 1 - |a - x| / 2, so an agent that reads the frame and holds its action on x
    earns 1 a step, one that acts at random about 2/3."""

    def __init__(self, side=16, steps=10):
        self.observation_space = spaces.Box(0, 255, (side, side, 3), np.uint8)
        self.action_space = spaces.Box(-1.0, 1.0, (1,), np.float32)
        self.side, self.steps = side, steps

    def _obs(self):
        return np.full((self.side, self.side, 3), int((self.x + 1) * 127.5), np.uint8)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        self.t, self.x = 0, float(self.np_random.uniform(-1, 1))
        return self._obs(), {}

    def step(self, action):
        reward = 1 - abs(float(action[0]) - self.x) / 2
        self.t += 1
        self.x = float(np.clip(self.x + self.np_random.normal(0, 0.3), -1, 1))
        return self._obs(), reward, False, self.t >= self.steps, {}


def test_the_toy_task_is_a_gymnasium_env():
    check_env(Brightness(), skip_render_check=True)


@pytest.mark.parametrize("agent,variant,side,extra", [
    ("sac", "absolute", 16, []), ("sac", "full", 16, []), ("rad", "full", 20, []), ("deepmdp", "absolute", 16, []),
    ("rad", "full", 20, ["--set", "model.shared_odl_encoder=true"]),  # the ODL with f' = f
])
def test_each_plug_in_agent_improves_its_return(server_factory, agent, variant, side, extra):
    # A one-step task: a short horizon makes its values quick to learn.
    server = server_factory(args=["--agent", agent, "--variant", variant, "--set", "train.prefill_steps=100",
                                  "--set", "sac.gamma=0.5", *extra])
    env = Brightness(side)
    with AgentClient(server.address, timeout=30) as c:
        st = c.status()
        assert (st.agent, st.variant) == (agent, variant)
        # Each agent's encoder head as its authors' code builds it: no tanh after RAD's LayerNorm.
        assert tomllib.loads(st.config_toml)["sac"]["head_tanh"] == (agent != "rad")
        trained = episode_returns(c, env, 300, eval=False, seed=0, wait=True)
        final = episode_returns(c, env, 10, eval=True, seed=1)
        st = c.status()
    # The first 10 episodes are the prefill's random actions.
    random = np.mean(trained[:10])
    assert st.gradient_steps > 2500 and st.model_version > 0
    # Acting at random earns ~6.7 (a standard deviation of ~0.2 over 10 episodes); these
    # reach 7.8-9.6 in 200 episodes, and ~9 in 300 (at 200, deepmdp once ended at 6.2, in
    # the full suite beside two training runs: which weights act when depends on timing).
    assert np.mean(final) > random + 0.8, (agent, variant, random, np.mean(final), dict(st.losses))
    assert ("actor/residual_kl" in st.losses) == (variant == "full")
    assert ("latent/transition" in st.losses) == (variant == "full" or agent == "deepmdp")


def test_a_plug_in_agent_refuses_what_it_cannot_act_in(server_factory):
    server = server_factory(args=["--agent", "rad"])
    with AgentClient(server.address, timeout=30) as c:
        for obs, why in [(spaces.Box(-1.0, 1.0, (4,), np.float32), "pixel observations"),
                         (spaces.Box(0, 255, (16, 16, 3), np.uint8), "larger for RAD's random crop")]:
            with pytest.raises(grpc.RpcError) as err:
                c.open_session(obs, spaces.Box(-1.0, 1.0, (1,), np.float32))
            assert err.value.code() == grpc.StatusCode.INVALID_ARGUMENT
            assert why in err.value.details(), err.value.details()


@pytest.mark.parametrize("agent,side", [("rad", 20), ("dreamer", 32)])
def test_attention_maps_are_drawn_from_a_checkpoint_and_its_runs_frames(server_factory, tmp_path, agent, side):
    from reswm_client import attention

    ckpt = tmp_path / "ckpt"
    server = server_factory(args=["--agent", agent, "--checkpoint-dir", str(ckpt), "--set", "train.prefill_steps=20"])
    env = Brightness(side)
    with AgentClient(server.address, timeout=30) as c:
        episode_returns(c, env, 4, eval=False, seed=0)
        c.save_checkpoint()
    server.stop()
    run = attention.maps_of(str(ckpt), count=5)
    assert run["frames"].shape == (5, side - 4 if agent == "rad" else side, side - 4 if agent == "rad" else side, 3)
    np.testing.assert_allclose(run["maps"].sum(axis=(1, 2)), 1.0, atol=1e-5)
    # The frames are the run's own: the episode's grey levels, as the env drew them.
    assert len(np.unique(run["frames"][0])) == 1
    out = tmp_path / "attention.png"
    attention.draw([run, run], out)
    assert out.stat().st_size > 1000
