"""Synthetic replay data for the final approach's tests: one-step moves on a Gaussian peak."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from agents.data import Transitions


def peak_transitions(peak: NDArray[np.float64], rng: np.random.Generator, n: int = 400) -> Transitions:
    """`n` random steps of at most one max step (1/12) in [0, 1]^4, rewarded -(1 - I) on a peak of width 0.15."""
    s = rng.uniform(0, 1, (n, 4))
    a = rng.uniform(-1 / 12, 1 / 12, (n, 4))
    s2 = np.clip(s + a, 0, 1)
    r = -(1 - np.exp(-np.sum(((s2 - peak) / 0.15) ** 2, axis=1)))
    return Transitions(s, a, r, s2, np.zeros(n, bool), np.zeros(n, bool))
