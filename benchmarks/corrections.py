"""Benchmark: machine evaluations per correction for the oracles and the classical optimisers.

Reproduce: `beamtune bench corrections --starts 100 --seed 0 --max-evals 200 --json benchmarks/results/corrections.json`
Every method starts from the same seeded uniform random settings on the noise-free simulator.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluation import random_starts
from agents.optimizers import OPTIMIZERS, correct_with_optimizer, correct_with_policy
from agents.oracles import StraightLineOracle, TimeOptimalOracle
from machine_interface.config import FermiSimConfig, make_env
from machine_interface.fermi_sim import FermiSimOptions

ORACLES = {"time-optimal": TimeOptimalOracle, "straight-line": StraightLineOracle}
METHODS: tuple[str, ...] = (*ORACLES, *OPTIMIZERS)
EXTRA = ("xopt-bo",)  # opt-in: Xopt's Bayesian optimisation (agents/xopt_bridge.py; needs `pip install xopt`)


def run_method(
    method: str, starts: np.ndarray, max_evals: int, seed: int, noise: float = 0.0,
    on_start: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    env = make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(noise=noise, seed=seed)))
    steps, successes = [], []
    t0 = time.perf_counter()
    for i, start in enumerate(starts):
        env.reset(options={"state": start.tolist()})
        if method in ORACLES:
            result = correct_with_policy(env, ORACLES[method](env), max_steps=max_evals, method=method)
        elif method == "xopt-bo":
            from agents.xopt_bridge import correct_with_xopt

            result = correct_with_xopt(env, max_evals=max_evals, seed=seed + i)
        else:
            result = correct_with_optimizer(env, method, max_evals=max_evals, seed=seed + i)
        if on_start is not None:
            on_start(method)
        steps.append(result.steps)
        successes.append(
            result.true_final_intensity is not None and result.true_final_intensity > env.threshold
            if noise
            else result.success
        )
    wall = time.perf_counter() - t0
    solved = np.array([s for s, ok in zip(steps, successes, strict=True) if ok], dtype=float)
    all_steps = np.array([s if ok else np.inf for s, ok in zip(steps, successes, strict=True)])
    return {
        "method": method,
        "success_rate": float(np.mean(successes)),
        "mean_steps_solved": float(solved.mean()) if solved.size else None,
        "std_steps_solved": float(solved.std()) if solved.size else None,
        "median_steps": float(np.median(all_steps)) if np.isfinite(np.median(all_steps)) else None,
        "max_steps_solved": int(solved.max()) if solved.size else None,
        "within_50": float(np.mean(all_steps <= 50)),
        "steps": steps,
        "wall_s": wall,
    }


def run(
    methods: Sequence[str] = METHODS, n_starts: int = 100, seed: int = 0, max_evals: int = 200, noise: float = 0.0,
    on_start: Callable[[str], None] | None = None,
) -> dict[str, Any]:
    unknown = [m for m in methods if m not in (*METHODS, *EXTRA)]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join((*METHODS, *EXTRA))}")
    starts = random_starts(n_starts, seed)
    return {
        "benchmark": "corrections",
        "command": f"beamtune bench corrections --starts {n_starts} --seed {seed} --max-evals {max_evals}"
        + (f" --noise {noise}" if noise else "")
        + f" --methods {','.join(methods)}",
        "n_starts": n_starts,
        "seed": seed,
        "max_evals": max_evals,
        "noise": noise,
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()),
        "results": [run_method(m, starts, max_evals, seed, noise, on_start) for m in methods],
    }


def write_json(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
