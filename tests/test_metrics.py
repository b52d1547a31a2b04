"""The control metrics against sequences whose answers are known."""
import numpy as np
import pytest

from reswm_client.metrics import control_metrics, energy, mean_abs_change, saturation, sign_changes, smoothness


def test_a_constant_action_scores_zero_change_and_zero_high_frequency():
    a = np.full((200, 2), 0.7)
    assert mean_abs_change(a) == 0.0
    assert smoothness(a) == pytest.approx(0.0, abs=1e-12)
    assert energy(a) == pytest.approx(200 * 2 * 0.49)


def test_mean_abs_change_by_hand():
    assert mean_abs_change([0.0, 1.0, -1.0, -1.0]) == pytest.approx((1 + 2 + 0) / 3)


def test_smoothness_grows_with_frequency():
    t = np.arange(500)
    scores = [smoothness(np.sin(2 * np.pi * f * t)) for f in (0.01, 0.05, 0.2, 0.4)]
    assert scores == sorted(scores) and scores[0] > 0
    # A pure tone at f (on a bin) scores 2·f·(n/2)/n = f.
    assert smoothness(np.sin(2 * np.pi * 0.1 * t)) == pytest.approx(0.1, rel=1e-6)


def test_alternating_actions_are_the_least_smooth():
    t = np.arange(100)
    bang_bang = np.where(t % 2 == 0, 1.0, -1.0)
    assert smoothness(bang_bang) > smoothness(np.sin(2 * np.pi * 0.05 * t))
    assert control_metrics(bang_bang)["mean_abs_change"] == pytest.approx(2.0)


def test_sign_changes_and_saturation_by_hand():
    assert sign_changes([1.0, -1.0, 1.0, -1.0]) == 1.0
    assert sign_changes([0.2, 0.5, 0.9, 0.1]) == 0.0
    # Per dimension: the first flips once in 3 steps, the second twice.
    assert sign_changes([[0.5, 0.5], [0.5, -0.5], [-0.5, 0.5], [-0.5, 0.5]]) == pytest.approx(3 / 6)
    assert sign_changes([0.3]) == 0.0
    assert saturation([0.95, -0.99, 0.5, -0.9]) == 0.5  # 0.9 itself is inside
    assert saturation([[1.0, 0.0], [0.0, 0.0]], bound=0.5) == 0.25
