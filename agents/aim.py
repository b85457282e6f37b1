"""The final approach: step to the best setting within one step, as a fitted landscape rates it.

The confirmed success needs the top of the ridge (on the twin one confirmation attempt succeeds 81 % of
the time at the peak, 39 % at I = 1.00), and a policy lands near the top but not on it. A model of the
landscape has the top as a fitted parameter. AE-DYNA rates settings with its ensemble's reward model,
NAF2 with a ridge fitted to its replay buffer; both search the same way here.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import cache
from typing import Annotated, Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.stats import qmc

FloatArray = NDArray[np.float64]

AIM_POINTS = 512  # search points per round
AIM_ROUNDS = 3  # rounds, each in a box a quarter as wide around the best so far
AIM_DESCRIPTION = ("the final approach: when the model's best setting within one step is rated at least this "
                   "reward (-0.05: I >= 0.95), step there instead of where the policy points; None: the policy alone")

AimAbove = Annotated[float | None, Field(ge=-1e6, le=1e6, description=AIM_DESCRIPTION)]


class FinalApproachConfig(BaseModel):
    """`aim_above`, declared once for every agent that takes the final approach.

    On where it was measured: AE-DYNA-SAC, twin seeds 0-9, confirmed success 0.94 -> 0.97 and 5 -> 7 of 10 solved
    within 300 real steps (benchmarks/decisions/021-refit-grid-and-aedyna-final-approach.md); ME-TRPO, twin seeds
    0-9 within 450, 9 -> 10 of 10 solved, median 300 -> 100 real steps
    (benchmarks/decisions/022-readback-anchor-and-metrpo-final-approach.md); NAF2, twin seeds 0-19 at 1000 real
    steps, 9 -> 13 of 20 solved, noise-free median 650 -> 400 (benchmarks/decisions/026-naf2-ridge-final-approach.md).
    Plain NAF, never measured with it, acts on its policy alone (agents.naf.NAFConfig)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    aim_above: AimAbove = -0.05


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
