"""Classical optimisers behind the "correct" contract: the fallback when no policy is trained,
and the named methods of "correct now" (SciPy's, the peak model, Xopt, a policy).

Every method runs inside the frame of agents.correction (start where the machine is, steps
of at most the max step, stop on a confirmed success, dial in, count writes and readings).
SciPy proposes settings; reaching one is done in clipped steps, each one evaluation.

The I = 0 plateau (a spot off a screen, ~20 % of random starts) gives a local optimiser
nothing to follow, so an optimiser that ends or stalls without success is restarted:
from the best setting seen when it saw any light, else from a seeded random setting.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from agents.base import Policy, follow_command
from agents.correction import (
    PLATEAU_INTENSITY,
    CorrectionLog,
    CorrectionResult,
    CorrectionStep,
    FirstProbe,
    run_correction,
)
from agents.peak_model import correct_with_peak_model
from machine_interface.env import MachineEnv

OptimizerName = Literal["cobyla", "nelder-mead", "powell", "peak-model"]
SCIPY_METHODS: tuple[str, ...] = ("cobyla", "nelder-mead", "powell")
# peak-model (agents/peak_model.py): a Gaussian fitted to the readings, stepped to its top
OPTIMIZERS: tuple[str, ...] = (*SCIPY_METHODS, "peak-model")


class _Stop(Exception):
    """Raised inside the objective to end the SciPy run (solved or out of evaluations)."""


class _MachineObjective(CorrectionLog):
    """The objective SciPy sees: -I at a proposed setting, reached in clipped steps."""

    def __init__(self, env: MachineEnv, max_evals: int, on_step: Callable[[CorrectionStep], None] | None) -> None:
        super().__init__(env, max_evals, on_step)
        self.calls_since_restart = 0  # proposals evaluated since the last (re)start

    def __call__(self, x: NDArray[np.float64]) -> float:
        goal = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        self.calls_since_restart += 1
        if self.calls_since_restart > goal.size + 1 and self.best_intensity <= PLATEAU_INTENSITY:
            raise _Stop  # the first simplex saw no light: restart elsewhere instead of shrinking
        while True:
            if self.solved or self.evals >= self.max_evals:
                raise _Stop
            info = self.step_toward(goal)
            if self.solved:
                raise _Stop
            if np.allclose(self.env.commanded_state, goal, atol=1e-6):
                return -float(info["estimate"])


def _run_scipy(method: str, objective: _MachineObjective, x0: NDArray[np.float64], step: float) -> None:
    bounds = [(0.0, 1.0)] * len(x0)
    try:
        if method == "cobyla":
            minimize(
                objective, x0, method="COBYLA", bounds=bounds, options={"rhobeg": step, "tol": 1e-4, "maxiter": 10_000}
            )
        elif method == "nelder-mead":
            simplex = np.vstack([x0] + [x0 + step * np.eye(len(x0))[i] for i in range(len(x0))])
            minimize(
                objective,
                x0,
                method="Nelder-Mead",
                bounds=bounds,
                options={"initial_simplex": np.clip(simplex, 0.0, 1.0), "xatol": 1e-4, "fatol": 1e-4, "maxfev": 10_000},
            )
        elif method == "powell":
            minimize(
                objective,
                x0,
                method="Powell",
                bounds=bounds,
                options={"direc": step * np.eye(len(x0)), "xtol": 1e-3, "ftol": 1e-4, "maxfev": 10_000},
            )
        else:
            raise ValueError(f"unknown optimiser '{method}'; choose one of {', '.join(OPTIMIZERS)}")
    except _Stop:
        pass


def correct_with_optimizer(
    env: gym.Env[Any, Any],
    method: str = "cobyla",
    max_evals: int = 100,
    initial_step: float | None = None,
    seed: int | None = None,
    on_step: Callable[[CorrectionStep], None] | None = None,
    first_probe: FirstProbe = "centre",
    **params: Any,
) -> CorrectionResult:
    """One correction from the machine's present setting (nothing is written before the first step).
    `params` go to the peak-model method (agents/peak_model.py)."""
    if method not in OPTIMIZERS:
        raise ValueError(f"unknown optimiser '{method}'; choose one of {', '.join(OPTIMIZERS)}")
    if max_evals < 1:
        raise ValueError("max_evals must be >= 1")
    if method == "peak-model":
        return correct_with_peak_model(env, max_evals=max_evals, seed=seed, on_step=on_step, first_probe=first_probe,
                                       **params)
    if params:
        raise ValueError(f"{method} takes no parameters {sorted(params)}")

    def drive(base: MachineEnv, objective: _MachineObjective, obs: NDArray[np.float32]) -> int:
        step = float(np.min(base.max_action)) if initial_step is None else initial_step
        rng = np.random.default_rng(seed)
        restarts, probes = -1, 0
        while not objective.solved and objective.evals < max_evals:
            restarts += 1
            evals_before = objective.evals
            x0 = base.commanded_state
            if objective.best_intensity <= PLATEAU_INTENSITY:
                # No light seen: no slope to follow. Walk toward the window's centre (the configured
                # reference), then seeded random settings, stopping at the first light (`probe`).
                first = probes == 0
                x0 = objective.walk(objective.probe(rng, probes, first_probe))
                probes += 1
                if objective.solved or objective.evals >= max_evals:
                    break
                if objective.best_intensity <= PLATEAU_INTENSITY and not first:
                    continue
            elif restarts > 0:
                x0 = objective.best_state  # restart where the light was, with a smaller simplex
                step = max(step / 2.0, 1e-3)
            objective.calls_since_restart = 0
            _run_scipy(method, objective, x0, step)
            if objective.evals == evals_before:
                break  # the optimiser converged without asking for anything new
        return max(restarts, 0)

    # the evaluation budget, not the episode horizon, ends a correction
    return run_correction(env, method, None, max_evals, on_step, drive, _MachineObjective)


def correct_with_policy(
    env: gym.Env[Any, Any],
    policy: Policy,
    max_steps: int = 10,
    method: str = "policy",
    on_step: Callable[[CorrectionStep], None] | None = None,
) -> CorrectionResult:
    """One correction driven by a trained policy (or an oracle), from the present setting."""

    def drive(base: MachineEnv, objective: CorrectionLog, obs: NDArray[np.float32]) -> int:
        # a recurrent policy's state (the tracked command), from the command in force, passed back each step
        state: Any = follow_command(policy, None, {"commanded_state": base.commanded_state.tolist()})
        start_unknown = state is None
        while not objective.solved and objective.evals < max_steps:
            first = np.array([objective.evals == 0 and start_unknown])
            action, state = policy.predict(obs, state=state, episode_start=first, deterministic=True)
            obs, info = objective.step(action)
            state = follow_command(policy, state, info)
        return 0

    return run_correction(env, method, max_steps, max_steps, on_step, drive)


# The "correct now" method when no trained policy exists: the one that met the twin's and the
# noisy simulator's targets under the confirmed success (benchmarks/decisions/011-confirmed-success-rule.md,
# benchmarks/decisions/012-peak-model-default-optimiser.md).
DEFAULT_METHOD = "peak-model"
CORRECTION_METHODS: tuple[str, ...] = (*OPTIMIZERS, "xopt-bo")


def correct_with_policy_then_optimizer(
    env: gym.Env[Any, Any],
    policy: Policy,
    max_steps: int = 100,
    hand_over_after: int = 10,
    seed: int | None = None,
) -> CorrectionResult:
    """A trained policy first; if it has not confirmed a success within `hand_over_after` steps, the
    default optimiser goes on from where the policy left the machine (its best setting, dialled in)
    for the rest of `max_steps`. A policy is verified on 10-step episodes; past them it can wander
    near the top without the success rule ever confirming (`bench shift`: 100-step corrections at a
    true intensity of 0.97-0.99), where an optimiser that models the peak from its readings confirms.
    The two parts are two safety-layer runs: a cancel in the optimiser's part applies `on_abort` from
    the setting the policy handed over."""
    first = correct_with_policy(env, policy, max_steps=min(hand_over_after, max_steps))
    if first.success or first.steps >= max_steps:
        return first
    rest = correct(env, DEFAULT_METHOD, max_evals=max_steps - first.steps, seed=seed)
    # the optimiser's step 0 is its reading where the policy left the machine: the policy's last
    trace = first.trace + [replace(step, step=step.step + first.steps) for step in rest.trace[1:]]
    result = replace(
        rest, method=f"{first.method}+{rest.method}", steps=first.steps + rest.steps,
        initial_intensity=first.initial_intensity, best_intensity=max(first.best_intensity, rest.best_intensity),
        restarts=first.restarts + rest.restarts, writes=first.writes + rest.writes,
        readings=first.readings + rest.readings, trace=trace, handed_over_after=first.steps,
    )
    result.summary = f"{rest.summary} (the policy for {first.steps} steps, then {rest.method})"
    return result


def correct(
    env: gym.Env[Any, Any],
    method: str = DEFAULT_METHOD,
    max_evals: int = 100,
    seed: int | None = None,
    on_step: Callable[[CorrectionStep], None] | None = None,
    **params: Any,
) -> CorrectionResult:
    """One correction by a named method without a trained policy (the default: `DEFAULT_METHOD`);
    `params` are the method's keyword options (e.g. `first_probe`, peak-model's `prior_weight`)."""
    if method == "xopt-bo":
        from agents.xopt_bridge import correct_with_xopt  # needs the optional dependency xopt

        return correct_with_xopt(env, max_evals=max_evals, seed=seed, on_step=on_step, **params)
    return correct_with_optimizer(env, method, max_evals=max_evals, seed=seed, on_step=on_step, **params)
