"""The final approach: step to the best setting within one step, as a fitted landscape rates it.

The confirmed success needs the top of the ridge (on the twin one confirmation attempt succeeds 81 % of
the time at the peak, 39 % at I = 1.00), and a policy lands near the top but not on it. A model of the
landscape has the top as a fitted parameter. AE-DYNA rates settings with its ensemble's reward model,
NAF2 with a ridge fitted to its replay buffer; both search the same way here.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.stats import qmc

FloatArray = NDArray[np.float64]

AIM_POINTS = 512  # search points per round
AIM_ROUNDS = 3  # rounds, each in a box a quarter as wide around the best so far
AIM_DESCRIPTION = ("the final approach: when the model's best setting within one step is rated at least this "
                   "reward (-0.05: I >= 0.95), step there instead of where the policy points; None: the policy alone")


@cache
def aim_points(dim: int) -> FloatArray:
    """The search points in [0, 1]^dim: one fixed scrambled Sobol set, so `predict` stays deterministic."""
    return np.asarray(qmc.Sobol(dim, scramble=True, seed=0).random(AIM_POINTS), dtype=np.float64)


def aimed_actions(
    settings: NDArray[Any], actions: NDArray[Any], rate: Callable[[FloatArray], FloatArray], aim_above: float,
    max_action: FloatArray, low: FloatArray, high: FloatArray,
    next_command: Callable[[FloatArray, FloatArray], FloatArray],
) -> FloatArray:
    """Per setting: where `rate` (settings (k, n) -> rewards (k,)) puts the best setting within one step at
    least `aim_above`, the step to it; elsewhere the policy's action. The policy's own next setting is the
    first candidate, so a search that finds nothing better keeps it."""
    actions = np.asarray(actions, np.float64)
    points = aim_points(len(max_action))
    flat_settings = np.asarray(settings, np.float64).reshape(-1, len(max_action))
    flat_actions = actions.reshape(flat_settings.shape).copy()
    for i, setting in enumerate(flat_settings):
        reach_low, reach_high = np.maximum(setting - max_action, low), np.minimum(setting + max_action, high)
        best = next_command(setting, flat_actions[i])
        value = float(rate(best[None])[0])
        box_low, box_high = reach_low, reach_high
        for _ in range(AIM_ROUNDS):
            candidates = box_low + (box_high - box_low) * points
            rated = rate(candidates)
            k = int(np.argmax(rated))
            if rated[k] > value:
                best, value = candidates[k], float(rated[k])
            half = (box_high - box_low) / 8
            box_low, box_high = np.maximum(best - half, reach_low), np.minimum(best + half, reach_high)
        if value >= aim_above:
            flat_actions[i] = np.clip(best - setting, -max_action, max_action)
    return flat_actions.reshape(actions.shape)
