"""A correction that aims at the peak: fit a Gaussian to the readings and step to its top.

Why: near the top of FERMI one reading carries 3-8 % noise, as much as the success band
is wide. SciPy's COBYLA and Nelder-Mead build their next move from a few single readings,
shrink their trust region on noise and stall a little below the threshold (measured on
the simulator with noise 0.03: 0.5-0.65 true success;
benchmarks/decisions/012-peak-model-default-optimiser.md). The FEL intensity over the
alignment is a (super-)Gaussian ridge (DESIGN.md: the 2020 data, the simulator's two
Gaussian spots), so log I is close to a quadratic near the top: a weighted
least-squares fit of log I over *all* readings seen (numpy's lstsq) averages the noise
instead of following it, and its vertex is the peak, not the threshold.

Each evaluation is one write of at most the max step toward the fitted vertex (within a
trust region around the best setting seen), as for every correction. Readings far below
the best enter the fit at a floor ("at most this"): leaving them out let a wrong vertex in
the dark stand for ever (measured: 0.92-0.98 true success on the twin, runs stuck at the
budget), counting them pulls it back. A quadratic in d dimensions has 1 + d + d(d+1)/2 coefficients; a
prior Hessian (an isotropic Gaussian of width `PRIOR_WIDTH`) makes the fit usable from
the first few readings and fades as data come in. When the vertex is where the machine
already is, the controller reads again instead of writing (a reading costs half a
step); a reading above the threshold starts the machine's confirmation as everywhere.
No light at all (the I = 0 plateau): walk toward the window's centre, then seeded random
settings, until the first light (`CorrectionLog.find_light`).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from agents.correction import (
    PLATEAU_INTENSITY,
    CorrectionLog,
    CorrectionResult,
    CorrectionStep,
    FirstProbe,
    run_correction,
)
from machine_interface.env import MachineEnv

METHOD = "peak-model"
PRIOR_WIDTH = 0.2  # normalised units: the prior Gaussian's width (the 2020 ridge: 0.1-0.14 stiff, ~1 flat)
# Weight of the prior Hessian (pseudo-observations): 1.0 held the simulator's flat ridge directions
# at the prior's curvature and stalled there (true success 0.80 on 40 noisy starts); 0.1: 0.975.
PRIOR_WEIGHT = 0.1
FIT_FRACTION = 0.05  # readings below this fraction of the best are left out of the fit (tails, pedestal)
# Trust region, in max steps around the best setting seen: grown on an improvement, halved on a step
# that lands below half the best (a quadratic far from its readings is a guess).
TRUST_START, TRUST_MIN, TRUST_MAX = 2.0, 0.5, 4.0
VERTEX_CURVATURE = 0.05  # least curvature (per max step squared) the vertex step assumes: bounds flat moves
ARRIVED = 0.25  # of a max step: closer than this to the vertex, read again instead of writing
REPEATS_BEFORE_PROBE = 2  # readings at one setting before an exploratory step (curvature needs spread)


def _features(d: NDArray[np.float64]) -> NDArray[np.float64]:
    """[1, d_i, d_i d_j (i <= j; 1/2 d_i^2 on the diagonal)] per row: log I = c + g.d + d.H.d / 2."""
    n = d.shape[1]
    rows, cols = np.triu_indices(n)
    quad = d[:, rows] * d[:, cols] * np.where(rows == cols, 0.5, 1.0)
    return np.hstack([np.ones((len(d), 1)), d, quad])


def fit_log_quadratic(
    states: NDArray[np.float64], values: NDArray[np.float64], centre: NDArray[np.float64], scale: float,
    prior_weight: float = PRIOR_WEIGHT,
) -> tuple[float, NDArray[np.float64], NDArray[np.float64]] | None:
    """Weighted ridge fit of log I around `centre` (coordinates in units of `scale`); None if too few readings.

    Weights grow with the intensity (relative noise is constant near the top, the pedestal's
    absolute noise dominates far from it); the quadratic part is pulled toward the prior."""
    best = float(np.max(values))
    floor = max(FIT_FRACTION * best, PLATEAU_INTENSITY)
    if (values > floor).sum() < 2:
        return None
    n = states.shape[1]
    d = (states - centre) / scale
    # readings below the floor (a tail, the dark) say "at most this": they enter at the floor, so a
    # vertex in the dark is pulled back instead of being kept by the readings that were left out
    y = np.log(np.maximum(values, floor))
    w = np.sqrt(np.maximum(values, floor) / best)
    features = _features(d)
    rows, cols = np.triu_indices(n)
    prior_h = -((scale / PRIOR_WIDTH) ** 2) * (rows == cols)
    # pseudo-rows: the prior on the Hessian, a faint one on the gradient and level (keeps lstsq well posed)
    k = features.shape[1]
    prior_rows = np.zeros((k, k))
    prior_target = np.zeros(k)
    prior_rows[0, 0] = 1e-3
    prior_target[0] = np.log(best)
    prior_rows[1 : 1 + n, 1 : 1 + n] = 1e-3 * np.eye(n)
    prior_rows[1 + n :, 1 + n :] = np.sqrt(prior_weight) * np.eye(k - 1 - n)
    prior_target[1 + n :] = np.sqrt(prior_weight) * prior_h
    a = np.vstack([features * w[:, None], prior_rows])
    b = np.concatenate([y * w, prior_target])
    theta = np.linalg.lstsq(a, b, rcond=None)[0]
    h = np.zeros((n, n))
    h[rows, cols] = theta[1 + n :]
    h = h + np.triu(h, 1).T
    return float(theta[0]), theta[1 : 1 + n], h


def vertex(
    gradient: NDArray[np.float64], hessian: NDArray[np.float64], floor: float
) -> NDArray[np.float64]:
    """The top of the fitted quadratic; directions the fit sees as flat or convex get curvature `floor`."""
    eigval, eigvec = np.linalg.eigh(hessian)
    eigval = np.minimum(eigval, -floor)
    return np.asarray(-(eigvec @ ((eigvec.T @ gradient) / eigval)), dtype=np.float64)


def correct_with_peak_model(
    env: gym.Env[Any, Any],
    max_evals: int = 100,
    seed: int | None = None,
    on_step: Callable[[CorrectionStep], None] | None = None,
    first_probe: FirstProbe = "centre",
    prior_weight: float = PRIOR_WEIGHT,
) -> CorrectionResult:
    """One correction from the present setting that steps to the fitted peak and confirms there."""
    if max_evals < 1:
        raise ValueError("max_evals must be >= 1")
    if prior_weight < 0:
        raise ValueError("prior_weight must be >= 0")

    def drive(base: MachineEnv, log: CorrectionLog, obs: Any) -> int:
        rng = np.random.default_rng(seed)
        step = float(np.min(base.max_action))
        probes = 0
        repeats = 0
        trust = TRUST_START
        best_seen = log.best_intensity
        n = base.commanded_state.size
        axis = 0
        while not log.solved and log.evals < max_evals:
            if log.best_intensity <= PLATEAU_INTENSITY:
                probes = log.find_light(rng, probes, first_probe)
                continue
            here = base.commanded_state
            states = np.array([s for s, _ in log.samples])
            values = np.array([v for _, v in log.samples])
            lit = values > max(FIT_FRACTION * float(values.max()), PLATEAU_INTENSITY)
            if lit.sum() < n + 1:
                # too few lit readings for a slope: probe one axis at a time, toward the window's inside
                direction = np.zeros(n)
                direction[axis % n] = 1.0 if here[axis % n] <= 0.5 else -1.0
                axis += 1
                log.step_toward(here + step * direction)
                repeats = 0
                continue
            centre = log.best_state
            fit = fit_log_quadratic(states, values, centre, step, prior_weight)
            if fit is None:
                log.step_toward(here + step * rng.choice([-1.0, 1.0], size=n))
                continue
            _, gradient, hessian = fit
            # a trust region around the best setting seen: far from the readings the quadratic is a guess
            # (a fit that sends the machine into the dark learns nothing there: those readings are left out)
            jump = np.clip(vertex(gradient, hessian, floor=VERTEX_CURVATURE), -trust, trust)
            goal = np.clip(centre + step * jump, 0.0, 1.0)
            if np.max(np.abs(goal - here)) < ARRIVED * step:
                if repeats < REPEATS_BEFORE_PROBE:
                    log.measure()  # at the fitted top: read again (no write), the fit averages it in
                    repeats += 1
                    continue
                # the same place read often enough: a small step aside teaches the fit its curvature
                goal = np.clip(here + 0.5 * step * rng.choice([-1.0, 1.0], size=n), 0.0, 1.0)
            repeats = 0
            info = log.step_toward(goal)
            value = float(info["estimate"])
            if value > best_seen:  # the model led somewhere better: trust it further
                best_seen, trust = value, min(trust * 1.5, TRUST_MAX)
            elif value < 0.5 * best_seen:  # it led somewhere much worse: trust it less
                trust = max(trust / 2.0, TRUST_MIN)
        return probes

    return run_correction(env, METHOD, None, max_evals, on_step, drive, CorrectionLog)
