"""Xopt over a Beamtune machine: an evaluator function, and Xopt's Bayesian optimisation as a correction.

The protocol is the one every correction follows (agents/correction.py): each machine
evaluation is one write of at most `max_action` (1/12 of the window) per axis, and the run
stops as soon as the intensity exceeds the threshold. Xopt's `max_travel_distances` keeps
each BO proposal within one such step of the last point, so a proposal is reached by exactly
one write and every row of Xopt's data is a real reading at the setting it names.
Needs the optional dependency `xopt` (pip install xopt; botorch, gpytorch, pandas).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from agents.correction import CorrectionLog, CorrectionResult, CorrectionStep, run_correction
from machine_interface.env import MachineEnv

OBJECTIVE = "intensity"


def variable_names(env: MachineEnv) -> list[str]:
    return [f"x{i}" for i in range(env.commanded_state.size)]


class MachineEvaluator(CorrectionLog):
    """An Xopt evaluator function: {x0..xn} in [0, 1] (normalised window) -> {"intensity": I/I_ref}.

    Each call is one clipped write toward the requested setting; `reached_x*` report where the
    machine actually went (the same as asked when the request is within one step).
    """

    def __init__(self, env: MachineEnv, max_evals: int = 100,
                 on_step: Callable[[CorrectionStep], None] | None = None) -> None:
        super().__init__(env, max_evals, on_step)
        self.names = variable_names(env)

    def __call__(self, inputs: dict[str, Any]) -> dict[str, float]:
        if self.solved or self.evals >= self.max_evals:
            raise RuntimeError("correction over: solved or out of evaluations")
        goal = np.clip(np.array([float(inputs[n]) for n in self.names]), 0.0, 1.0)
        info = self.step_toward(goal)
        reached = self.env.commanded_state
        return {OBJECTIVE: float(info["estimate"]), **{f"reached_{n}": float(v) for n, v in zip(self.names, reached,
                                                                                                   strict=True)}}


def correct_with_xopt(
    env: Any,
    max_evals: int = 100,
    seed: int | None = None,
    beta: float = 2.0,
    on_step: Callable[[CorrectionStep], None] | None = None,
) -> CorrectionResult:
    """One correction by Xopt's upper-confidence-bound BO, from the machine's present setting,
    in the frame every correction shares (a safety-layer run, confirmed success, dial-in)."""
    import pandas as pd
    import torch

    # Importing Xopt's BO sets torch's *process-wide* default dtype to float64; an agent trained
    # later in the same worker (NAF2) would then mix float32 and float64. Keep float64 for the
    # correction only.
    previous_dtype = torch.get_default_dtype()
    from xopt import VOCS, Evaluator, Xopt
    from xopt.generators.bayesian import UpperConfidenceBoundGenerator

    if not isinstance(env.unwrapped, MachineEnv):
        raise TypeError("Xopt corrections need a Beamtune MachineEnv")
    if seed is not None:
        torch.manual_seed(seed)
    rng = np.random.default_rng(seed)

    def drive(base: MachineEnv, evaluator: MachineEvaluator, obs: Any) -> int:
        names = evaluator.names
        step = float(np.min(base.max_action))
        vocs = VOCS(variables={n: [0.0, 1.0] for n in names}, objectives={OBJECTIVE: "MAXIMIZE"})
        generator = UpperConfidenceBoundGenerator(vocs=vocs, beta=beta, max_travel_distances=[step] * len(names))
        optimizer = Xopt(evaluator=Evaluator(function=evaluator), generator=generator)
        here = base.commanded_state
        initial = float(evaluator.last_info["intensity"])
        optimizer.add_data(pd.DataFrame([{**dict(zip(names, here, strict=True)), OBJECTIVE: initial}]))
        while not evaluator.solved and evaluator.evals < min(2, max_evals):  # two probes: a GP needs a slope
            probe = np.clip(base.commanded_state + rng.uniform(-step, step, size=here.size), 0.0, 1.0)
            optimizer.evaluate_data(pd.DataFrame([dict(zip(names, probe, strict=True))]))
        while not evaluator.solved and evaluator.evals < max_evals:
            optimizer.step()
        return 0

    torch.set_default_dtype(torch.float64)
    try:
        # the evaluation budget, not the episode horizon, ends a correction
        return run_correction(env, "xopt-bo", None, max_evals, on_step, drive, MachineEvaluator)
    finally:
        torch.set_default_dtype(previous_dtype)
