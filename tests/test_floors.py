"""Scripted floors: the random policy and each constant action, on a run's baseline seeds."""
import json

import gymnasium as gym
import numpy as np
import pytest
from gymnasium import spaces

from reswm_client import floors as floors_cli
from reswm_client.experiment import random_returns
from reswm_client.floors import action_names, floors, table


class Lanes(gym.Env):
    """Action 1 pays 1 a step; action 2 ends the episode at once, paying the seed's last digit;
    action 0 pays nothing. Episodes last 10 steps at most."""

    observation_space = spaces.Box(0, 10, (1,), np.float32)
    action_space = spaces.Discrete(3)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self.t = 0
        if seed is not None:  # the driver resets unseeded after each episode too
            self.bonus = float(seed % 10)
        return np.zeros(1, np.float32), {}

    def step(self, action):
        self.t += 1
        if action == 2:
            return np.zeros(1, np.float32), self.bonus, True, False, {}
        return np.zeros(1, np.float32), float(action == 1), False, self.t == 10, {}


def test_each_constant_action_scores_what_it_alone_pays():
    rows = floors(Lanes(), episodes=3, seed=4)
    assert [r["policy"] for r in rows] == ["random", "always 0", "always 1", "always 2"]
    by = {r["action"]: r for r in rows[1:]}
    assert by[0]["returns"] == [0.0] * 3 and by[0]["lengths"] == [10] * 3
    assert by[1]["returns"] == [10.0] * 3
    # The seeds are the baseline's, 1004-1006, in order: their last digits are what action 2 pays.
    assert by[2]["returns"] == [4.0, 5.0, 6.0] and by[2]["lengths"] == [1, 1, 1]
    assert by[2]["mean"] == pytest.approx(5.0)


def test_the_random_row_is_the_runs_random_baseline():
    rows = floors(Lanes(), episodes=4, seed=7)
    assert rows[0]["returns"] == random_returns(Lanes(), 4, 7)


def test_names_fall_back_to_indices_and_the_table_has_a_row_per_policy():
    env = Lanes()
    assert action_names(env) == ["0", "1", "2"]
    text = table(floors(env, episodes=2, seed=0))
    assert text.count("\n") == 1 + 4
    assert "| always 1 | 10.0 | 10, 10 | 10, 10 |" in text


def test_a_continuous_env_is_refused():
    class Box(Lanes):
        action_space = spaces.Box(-1, 1, (1,), np.float32)

    with pytest.raises(ValueError, match="discrete"):
        floors(Box(), episodes=1, seed=0)


def test_the_command_writes_its_rows(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(floors_cli, "make_env", lambda env_id: Lanes())
    out = tmp_path / "floors.json"
    assert floors_cli.main(["toy/lanes", "--episodes", "2", "--seed", "4", "--out", str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["mean"] for r in rows[1:]] == [0.0, 10.0, 4.5]
    assert "always 2" in capsys.readouterr().out


def test_an_atari_games_actions_are_named_as_ale_names_them():
    import reswm_envs

    env = reswm_envs.make("atari/assault")
    try:
        assert action_names(env) == ["NOOP", "FIRE", "UP", "RIGHT", "LEFT", "RIGHTFIRE", "LEFTFIRE"]
    finally:
        env.close()


def test_the_command_refuses_an_unknown_env_in_one_line(capsys):
    assert floors_cli.main(["mujoco/ant"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and "mujoco" in err
