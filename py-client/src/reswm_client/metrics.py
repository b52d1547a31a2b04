"""Control metrics of an action sequence (the paper's RQ2: smoother, cheaper control).

Each takes ``actions`` of shape [T, A] (or [T]) in the policy's space, one episode.
"""
from __future__ import annotations

import numpy as np


def _as_2d(actions) -> np.ndarray:
    a = np.asarray(actions, dtype=np.float64)
    return a[:, None] if a.ndim == 1 else a


def mean_abs_change(actions) -> float:
    """Mean over steps and dimensions of |a_t − a_{t−1}|; 0 for a constant action."""
    a = _as_2d(actions)
    if len(a) < 2:
        return 0.0
    return float(np.abs(np.diff(a, axis=0)).mean())


def smoothness(actions) -> float:
    """High-frequency content, CAPS-style: ``2·Σ f·|A(f)| / n`` over the one-sided
    spectrum (f in cycles per step), averaged over action dimensions. Lower is
    smoother; a constant scores 0 and a sinusoid scores in proportion to its frequency."""
    a = _as_2d(actions)
    n = len(a)
    if n < 2:
        return 0.0
    amplitude = np.abs(np.fft.rfft(a, axis=0))  # [n//2 + 1, A]
    freqs = np.fft.rfftfreq(n)[:, None]
    return float((2.0 * (freqs * amplitude).sum(axis=0) / n).mean())


def energy(actions) -> float:
    """Σ_t ‖a_t‖²."""
    a = _as_2d(actions)
    return float((a**2).sum())


def sign_changes(actions) -> float:
    """The share of steps t ≥ 1 at which a_t's sign differs from a_{t−1}'s, over dimensions:
    1 for bang-bang alternation, 0 for a policy that keeps to one side."""
    a = _as_2d(actions)
    if len(a) < 2:
        return 0.0
    s = np.sign(a)
    return float((s[1:] != s[:-1]).mean())


def saturation(actions, bound: float = 0.9) -> float:
    """The share of steps and dimensions with |a_t| > ``bound``: how much of the time the
    policy sits at the edge of its box."""
    a = _as_2d(actions)
    return float((np.abs(a) > bound).mean()) if a.size else 0.0


def control_metrics(actions) -> dict[str, float]:
    return {
        "mean_abs_change": mean_abs_change(actions),
        "smoothness": smoothness(actions),
        "energy": energy(actions),
    }
