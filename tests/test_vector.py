"""Many envs from one process: VectorDriver, its autoreset, and the runner and harness over it."""
import json
import time

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from helpers import assert_residual_chain
from reswm_client import AgentClient, experiment
from reswm_client.client import Action, Session
from reswm_client.runner import run
from reswm_client.vector import VectorDriver, make_vector_env

SAME_STEP = gym.vector.AutoresetMode.SAME_STEP


class Countdown(gym.Env):
    """Observation = [steps left, 0]; terminates at 0. A 2-dim box action, reward 1 per step."""

    observation_space = spaces.Box(-100, 100, (2,), np.float32)
    action_space = spaces.Box(-1.0, 1.0, (2,), np.float32)

    def __init__(self, length):
        self.length = length

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.left = self.length
        return np.array([self.left, 0], np.float32), {}

    def step(self, action):
        self.left -= 1
        return np.array([self.left, 0], np.float32), 1.0, self.left == 0, False, {}


def countdowns(lengths):
    return gym.vector.SyncVectorEnv([lambda n=n: Countdown(n) for n in lengths], autoreset_mode=SAME_STEP)


class RecordingClient:
    """Stands in for the gRPC client in a unit test of the driver's bookkeeping: keeps every
    call's items and answers zero actions (the end-to-end tests below use the real server)."""

    def __init__(self):
        self.acts, self.observes, self.opened = [], [], 0

    def open_session(self, observation_space, action_space, eval=False):
        self.opened += 1
        return Session(self, self.opened, observation_space, action_space, eval)

    def act_many(self, batch):
        self.acts.append([(s.id, float(o[0])) for s, o in batch])
        zero = np.zeros(2, np.float32)
        return [Action(action=zero, residual=zero, env_action=zero, policy_version=0) for _ in batch]

    def observe_many(self, batch):
        self.observes.append([(s.id, float(o[0]), r, t, u) for s, o, r, t, u in batch])
        return 0


def test_one_act_and_one_observe_per_step_final_observations_and_resets():
    client = RecordingClient()
    driver = VectorDriver(countdowns([2, 3]), client)
    episodes = []
    driver.on_episode(episodes.append)
    driver.reset(seed=0)
    driver(steps=12)  # 6 steps of both envs
    assert driver.steps == 12 and len(client.acts) == len(client.observes) == 6
    a, b = (s.id for s in driver.sessions)
    # Env 0 ends every 2 steps: Observe gets the final observation (0), the next Act the
    # new episode's first (2); env 1 likewise every 3.
    assert [[x[1] for x in step] for step in client.acts] == [[2, 3], [1, 2], [2, 1], [1, 3], [2, 2], [1, 1]]
    assert [[(x[1], x[3]) for x in step] for step in client.observes] == [
        [(1, False), (2, False)], [(0, True), (1, False)], [(1, False), (0, True)],
        [(0, True), (2, False)], [(1, False), (1, False)], [(0, True), (0, True)],
    ]
    assert all([x[0] for x in step] == [a, b] for step in client.acts + client.observes)
    assert [(e.env, e.length, e.ret) for e in episodes] == [(0, 2, 2.0), (1, 3, 3.0), (0, 2, 2.0), (0, 2, 2.0),
                                                             (1, 3, 3.0)]
    assert [e.index for e in episodes] == [0, 1, 2, 3, 4] and driver.episode_steps.tolist() == [0, 0]


def test_when_one_session_is_reclaimed_all_are_reopened_and_none_left_open(server_factory):
    server = server_factory(args=["--set", "act.session_idle_s=1"])
    with AgentClient(server.address, timeout=30) as c:
        driver = VectorDriver(countdowns([50, 50]), c)
        driver.reset(seed=0)
        driver(steps=2 * 4)
        kept = driver.sessions[1]
        obs = np.array([9, 0], np.float32)
        deadline = time.monotonic() + 2.5
        while time.monotonic() < deadline:  # session 1 keeps calling, session 0 idles
            kept.act(obs)
            kept.observe(obs, 0.0, False, False)
            time.sleep(0.05)
        assert c.status().sessions_reclaimed == 1
        old = [s.id for s in driver.sessions]
        driver(steps=2 * 3)  # the Act names session 0; the driver reopens both
        st = c.status()
        assert all(s.id not in old for s in driver.sessions)
        # Session 1 was closed, not left open beside its successor: its episode is stored.
        assert (st.open_sessions, st.sessions_reclaimed, st.episodes_stored) == (2, 1, 2)


def test_every_episode_reaches_the_server_whole(client):
    lengths = [3, 5, 7, 4]
    driver = VectorDriver(countdowns(lengths), client)
    per_env = [[] for _ in lengths]
    episodes = []
    driver.on_episode(episodes.append)

    @driver.on_step
    def keep(step):
        for i, s in enumerate(driver.sessions):
            per_env[i].append((s.last, step.terminated[i]))

    driver.reset(seed=0)
    driver(steps=4 * 30)
    st = client.status()
    # One forward pass per step for all four envs: one Act call carried them.
    assert (st.act_items, st.act_forward_passes) == (4 * 30, 30)
    assert st.steps_ingested == 120 and st.episodes_stored == len(episodes) == sum(30 // n for n in lengths)
    # Each env's episodes start from a_{-1} = 0 where the env reset it: the server saw
    # every boundary where it was.
    for i, records in enumerate(per_env):
        episode = []
        for last, terminated in records:
            episode.append((last, None))
            if terminated:
                assert len(episode) == lengths[i]
                assert_residual_chain(episode)
                episode = []
    open_steps = driver.episode_steps
    assert open_steps.tolist() == [30 % n for n in lengths] == [0, 0, 2, 2]
    driver.close()
    st = client.status()
    # Closing stores the unfinished ones as truncated, less each one's last step (its next
    # frame would have come with the next Act: README, session lifecycle).
    assert st.episodes_stored == len(episodes) + 2 and st.open_sessions == 0
    assert st.replay_steps == 120 - 2


def test_async_envs_with_the_runner(server):
    envs = make_vector_env("CartPole-v1", 3, mode="async")
    try:
        with AgentClient(server.address, timeout=30) as c:
            summary = run(envs, c, 90, seed=1, progress=False)
            st = c.status()
    finally:
        envs.close()
    assert summary.env_steps == 90 and summary.episodes == len(summary.returns) > 0
    # CartPole's random-ish episodes are short: many ended in 30 steps of 3 envs, and the
    # ones the budget cut were stored as truncated when the runner closed their sessions.
    assert st.steps_ingested == 90
    unfinished = st.episodes_stored - summary.episodes
    assert 0 <= unfinished <= 3 and st.replay_steps == 90 - unfinished
    assert st.act_forward_passes == 30 and st.open_sessions == 0


def test_experiment_trains_from_several_envs(tmp_path):
    args = ["--name", "v", "--root", str(tmp_path), "--env", "dmc/cartpole-swingup", "--env-arg", "obs_type=state",
            "--env-arg", "action_repeat=8", "--variants", "full", "--seeds", "0", "--preset", "tiny",
            "--steps", "500", "--eval-every", "250", "--eval-episodes", "1", "--random-episodes", "1", "--envs", "4",
            "--set", "train.prefill_steps=250"]
    assert experiment.main(args) == 0
    (summary,) = tmp_path.rglob("summary.json")
    rows = [json.loads(line) for line in (summary.parent / "metrics.jsonl").read_text().splitlines()]
    trains = [r for r in rows if r["type"] == "train"]
    evals = [r for r in rows if r["type"] == "eval"]
    # 4 envs of 125-step episodes: 500 steps are one episode of each, all logged.
    assert len(trains) == 4 and all(r["return"] >= 0 for r in trains)
    assert [e["agent_steps"] for e in evals] == [0, 252, 500] and evals[-1]["gradient_steps"] > 0
    assert json.loads(summary.read_text())["envs"] == 4
