"""Drives a gymnasium env, or a vector env of many, against the agent server, with a progress bar."""
from __future__ import annotations

import ast
import time
from dataclasses import dataclass, field

import gymnasium as gym
from tqdm import tqdm

from reswm_client.client import AgentClient
from reswm_client.driver import Driver, Episode, Step
from reswm_client.vector import VectorDriver, VectorStep


def env_kwargs(pairs: list[str]) -> dict:
    """`key=value` strings as keyword arguments, values parsed as Python literals where they parse."""
    out = {}
    for pair in pairs:
        key, sep, value = pair.partition("=")
        if not sep:
            raise SystemExit(f"--env-arg expects key=value, got {pair!r}")
        try:
            out[key] = ast.literal_eval(value)
        except (ValueError, SyntaxError):
            out[key] = value
    return out


@dataclass
class Summary:
    env_steps: int = 0
    episodes: int = 0
    returns: list[float] = field(default_factory=list)
    seconds: float = 0.0
    policy_version: int = 0

    @property
    def mean_return(self) -> float:
        return sum(self.returns) / len(self.returns) if self.returns else float("nan")

    def __str__(self) -> str:
        rate = self.env_steps / self.seconds if self.seconds else 0.0
        last = f"{self.returns[-1]:.1f}" if self.returns else "-"
        return (
            f"{self.env_steps} agent steps, {self.episodes} episodes in {self.seconds:.1f} s "
            f"({rate:.1f} steps/s); return mean {self.mean_return:.1f}, last {last}; "
            f"policy version {self.policy_version}"
        )


def run(
    env: gym.Env | gym.vector.VectorEnv,
    client: AgentClient,
    steps: int,
    *,
    seed: int = 0,
    eval: bool = False,
    progress: bool = True,
) -> Summary:
    """Steps ``env`` for ``steps`` agent steps (summed over the envs of a vector env, each
    its own session). An episode the budget cuts short is left out of the returns (the
    server stores it as truncated when the session closes)."""
    if isinstance(env, gym.vector.VectorEnv):
        driver = VectorDriver(env, client, eval=eval)
        close = driver.close
    else:
        agent = client.open_session(env.observation_space, env.action_space, eval=eval)
        driver = Driver(env, agent)
        close = agent.close
    summary = Summary()
    bar = tqdm(total=steps, unit="step", disable=not progress, dynamic_ncols=True)

    @driver.on_step
    def count(step: Step | VectorStep) -> None:
        summary.env_steps += step.n
        summary.policy_version = step.policy_version if isinstance(step, VectorStep) else agent.last.policy_version
        bar.update(step.n)

    @driver.on_episode
    def report(ep: Episode) -> None:
        summary.episodes += 1
        summary.returns.append(ep.ret)
        bar.set_postfix(ret=f"{ep.ret:.1f}", mean=f"{summary.mean_return:.1f}", eps=summary.episodes,
                        v=summary.policy_version)

    start = time.monotonic()
    try:
        driver.reset(seed=seed)
        driver(steps=steps)
    finally:
        bar.close()
        close()
    summary.seconds = time.monotonic() - start
    return summary
