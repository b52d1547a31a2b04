"""Every variant of the paper, on every kind of env, through the real server."""
import re
import tomllib

import numpy as np
import pytest

import reswm_envs
from helpers import TANH_ATOL, run_episode, wait_for_gradient_steps
from reswm_client import AgentClient

ENVS = {
    "continuous-pixels": ("dmc/cartpole-swingup", {}),
    "continuous-vector": ("dmc/cartpole-swingup", {"obs_type": "state"}),
    "discrete-pixels": ("atari/pong", {}),
}


@pytest.mark.parametrize("variant", ["full", "absolute", "no-odl", "no-reg", "plain"])
@pytest.mark.parametrize("kind", list(ENVS))
def test_variant_acts_and_trains(server_factory, variant, kind):
    env_id, kwargs = ENVS[kind]
    env = reswm_envs.make(env_id, **kwargs)
    server = server_factory(args=["--variant", variant])
    with AgentClient(server.address) as c:
        agent = c.open_session(env.observation_space, env.action_space)
        records, _ = run_episode(agent, env, seed=0, max_steps=80)
        status = wait_for_gradient_steps(c, 3)
        assert status.variant == variant
        assert status.gradient_steps >= 3, status.trainer_message
        assert all(np.isfinite(v) for v in status.losses.values()), dict(status.losses)
        assert {"wm/total", "actor/loss", "critic/loss"} <= set(status.losses)
        # What each variant switches: the regularizers in the actor's loss (full, no-odl)...
        regularized = status.losses["actor/regularizer"]
        assert (regularized > 0) == (variant in ("full", "no-odl")), (variant, regularized)

    prev = np.zeros_like(records[0][0].action)
    composed = []
    for rec, env_action in records:
        assert env.action_space.contains(env_action)
        if kind == "discrete-pixels":
            onehot = np.eye(env.action_space.n, dtype=np.float32)[env_action]
            np.testing.assert_array_equal(rec.action, onehot)
            if variant in ("absolute", "plain"):
                np.testing.assert_array_equal(rec.residual, onehot - prev)
        else:
            if variant in ("absolute", "plain"):
                # The reply's residual is the change a_t − a_{t−1}; a_t is not composed from it.
                np.testing.assert_allclose(rec.residual, rec.action - prev, atol=TANH_ATOL)
                composed.append(np.allclose(rec.action, np.tanh(prev + rec.residual), atol=1e-3))
            else:
                np.testing.assert_allclose(rec.action, np.tanh(prev + rec.residual), atol=TANH_ATOL)
        prev = rec.action
    if variant in ("absolute", "plain") and kind.startswith("continuous"):
        assert not all(composed), "absolute actions look residual-composed"


def test_only_no_odl_drops_the_odls_second_encoder(server_factory):
    """f' (the encoder of o_{t-1}) exists in every variant but no-odl: fewer weights without it."""
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    sizes = {}
    for variant in ["full", "absolute", "no-odl", "no-reg", "plain"]:
        server = server_factory(args=["--variant", variant])
        with AgentClient(server.address) as c:
            c.open_session(env.observation_space, env.action_space)
        assert server.wait_for("acting model")
        line = next(line for line in server.log if "acting model" in line)
        sizes[variant] = int(re.search(r": (\d+) parameters", line).group(1))
    assert sizes["plain"] == sizes["no-odl"] < sizes["full"] == sizes["no-reg"] == sizes["absolute"], sizes


def test_discrete_eval_follows_the_residual_logits_rule(server_factory):
    """Deterministic discrete acting, where asked for (eval sessions draw by default):
    a_t = argmax(κ·onehot(a_{t-1}) + δℓ_t)."""
    env = reswm_envs.make("atari/pong")
    server = server_factory(args=["--set", "model.discrete_kappa=3.0", "--set", "model.discrete_eval_sample=false"])
    with AgentClient(server.address) as c:
        kappa = tomllib.loads(c.status().config_toml)["model"]["discrete_kappa"]
        agent = c.open_session(env.observation_space, env.action_space, eval=True)
        records, _ = run_episode(agent, env, seed=0, max_steps=60)
    assert kappa == 3.0
    prev = np.zeros(env.action_space.n, np.float32)
    for rec, env_action in records:
        assert int(np.argmax(kappa * prev + rec.residual)) == env_action
        prev = rec.action


@pytest.mark.parametrize("switch", ["model.transition_prev_action=true", "model.shared_odl_encoder=true"])
def test_model_switches_act_and_train(server_factory, switch):
    env = reswm_envs.make("dmc/cartpole-swingup", obs_type="state")
    server = server_factory(args=["--set", switch])
    with AgentClient(server.address) as c:
        agent = c.open_session(env.observation_space, env.action_space)
        records, _ = run_episode(agent, env, seed=0, max_steps=80)
        status = wait_for_gradient_steps(c, 3)
        key, value = switch.split("=")
        section, name = key.split(".")
        assert tomllib.loads(status.config_toml)[section][name] is True
        assert status.gradient_steps >= 3 and all(np.isfinite(v) for v in status.losses.values())
    prev = np.zeros(1, np.float32)
    for rec, _ in records:
        np.testing.assert_allclose(rec.action, np.tanh(prev + rec.residual), atol=TANH_ATOL)
        prev = rec.action
