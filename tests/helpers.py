"""Shared by the end-to-end tests: play episodes against the server, check what comes back."""
import pathlib
import time
import tomllib

import numpy as np
from gymnasium.wrappers import TimeLimit

from reswm_client.driver import Driver

TANH_ATOL = 2e-6


def run_episode(agent, env, seed, max_steps=None):
    """One episode (cut at ``max_steps``, reported as truncated); returns per-step
    (server action record, env action) and the return."""
    if max_steps is not None:
        env = TimeLimit(env, max_steps)
    driver = Driver(env, agent)
    records, returns = [], []
    driver.on_step(lambda step: records.append((agent.last, step.action)))
    driver.on_episode(lambda ep: returns.append(ep.ret))
    driver.reset(seed=seed)
    driver(episodes=1)
    return records, returns[0]


def assert_residual_chain(records):
    """a_t == tanh(a_{t-1} + δa_t) at every step, with a_{-1} = 0."""
    prev = np.zeros_like(records[0][0].action)
    for t, (rec, _) in enumerate(records):
        np.testing.assert_allclose(rec.action, np.tanh(prev + rec.residual), rtol=0, atol=TANH_ATOL,
                                   err_msg=f"step {t}")
        prev = rec.action


def running(pid):
    """False once ``pid`` has exited (gone, or a zombie that init has not reaped yet)."""
    try:
        return pathlib.Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:  # gone (a read racing its exit can also say ESRCH)
        return False


def latest_checkpoint(ckpt):
    """The name of the checkpoint folder ``ckpt/latest`` points to, and its state.toml."""
    name = (ckpt / "latest").read_text().strip()
    return name, tomllib.loads((ckpt / name / "state.toml").read_text())


def wait_for_gradient_steps(client, n, timeout=60.0):
    """Polls status until the trainer has taken ``n`` gradient steps (or time runs out)."""
    deadline = time.monotonic() + timeout
    while client.status().gradient_steps < n and time.monotonic() < deadline:
        time.sleep(0.05)
    return client.status()


def episode_returns(client, env, episodes, eval, seed, wait=False):
    """The returns of ``episodes`` episodes in a new session; with ``wait``, each episode end
    waits while the trainer is behind, so the train ratio holds however slow the machine."""
    session = client.open_session(env.observation_space, env.action_space, eval=eval)
    driver, out = Driver(env, session), []
    driver.on_episode(lambda ep: out.append(ep.ret))
    driver.reset(seed=seed)
    for _ in range(episodes):
        driver(episodes=1)
        while wait and client.status().trainer_behind:
            time.sleep(0.01)
    return out
