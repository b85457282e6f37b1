"""Benchmark: corrections on the simulator or on the FERMI twin, judged on the truth.

Reproduce: `beamtune bench corrections --starts 100 --seed 0 --max-evals 200 --json benchmarks/results/corrections.json`
(noise-free simulator) or `beamtune bench corrections --env twin --starts 100 --seed 0 --json F` (the
twin fitted to the real July 2020 data: its landscape, 11-shot noise, stale read-backs, frozen readings).
Every method starts from the same seeded uniform random settings. Per correction it records the
steps (optimiser or policy evaluations), the writes and readings (machine time = their sum), the
compute time, whether the correction reported a success (measured: confirmed by the machine's
success rule) and whether it was true (the noise-free intensity at the setting left on the
machine, after dial-in, is above the threshold). A false success is a reported one that is not
true; its rate is over all corrections.
"""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np

from agents.correction import CorrectionResult
from agents.evaluation import random_starts
from agents.optimizers import (
    CORRECTION_METHODS,
    DEFAULT_METHOD,
    OPTIMIZERS,
    correct,
    correct_with_policy,
)
from agents.oracles import StraightLineOracle, TimeOptimalOracle
from machine_interface.config import FermiSimConfig, FermiTwinConfig, make_env
from machine_interface.env import MachineEnv
from machine_interface.fermi_sim import FermiSimOptions
from machine_interface.fermi_twin import FermiTwinOptions
from machine_interface.success import SuccessConfig

EnvName = Literal["sim", "twin"]
ORACLES = {"time-optimal": TimeOptimalOracle, "straight-line": StraightLineOracle}
METHODS: tuple[str, ...] = (*ORACLES, *OPTIMIZERS)
# opt-in beyond METHODS: Xopt's BO (agents/xopt_bridge.py, needs `pip install xopt`) and the default method
EXTRA = tuple(m for m in CORRECTION_METHODS if m not in METHODS)
ENVS: tuple[str, ...] = ("sim", "twin")


def make_bench_env(env: EnvName, seed: int, noise: float = 0.0, lag: float = 0.0,
                   success: SuccessConfig | None = None) -> MachineEnv:
    """The benchmark's machine: the simulator (noise, lag as given) or the twin (all it replays)."""
    extra: dict[str, Any] = {} if success is None else {"success": success}
    if env == "twin":
        if noise or lag:
            raise ValueError("the twin replays the noise and lag measured in its data; --noise/--lag are sim options")
        return make_env(FermiTwinConfig(name="fermi-2020-twin", twin=FermiTwinOptions(seed=seed), **extra))
    if env != "sim":
        raise ValueError(f"unknown env '{env}'; choose one of {', '.join(ENVS)}")
    return make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(noise=noise, lag=lag, seed=seed), **extra))


def _true_success(result: CorrectionResult, env: MachineEnv) -> bool:
    if result.true_final_intensity is None:  # a backend that does not know the truth
        return result.success
    return result.true_final_intensity > env.threshold


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if len(values) else None


def run_method(
    method: str, starts: np.ndarray, max_evals: int, seed: int, noise: float = 0.0,
    on_start: Callable[[str], None] | None = None, env_name: EnvName = "sim", lag: float = 0.0,
    success: SuccessConfig | None = None, params: dict[str, Any] | None = None,
) -> dict[str, Any]:
    env = make_bench_env(env_name, seed, noise, lag, success)
    rows: list[dict[str, Any]] = []
    t0 = time.perf_counter()
    for i, start in enumerate(starts):
        env.reset(options={"state": start.tolist()})
        c0 = time.process_time()
        if method in ORACLES:
            result = correct_with_policy(env, ORACLES[method](env), max_steps=max_evals, method=method)
        else:
            result = correct(env, method, max_evals=max_evals, seed=seed + i, **(params or {}))
        compute = time.process_time() - c0
        if on_start is not None:
            on_start(method)
        true = _true_success(result, env)
        rows.append({"steps": result.steps, "writes": result.writes, "readings": result.readings,
                     "success": result.success, "true_success": true, "compute_s": compute,
                     "true_final_intensity": result.true_final_intensity, "final_intensity": result.final_intensity})
    wall = time.perf_counter() - t0
    steps = [r["steps"] for r in rows]
    true_ok = [r["true_success"] for r in rows]
    solved = np.array([s for s, ok in zip(steps, true_ok, strict=True) if ok], dtype=float)
    all_steps = np.array([s if ok else np.inf for s, ok in zip(steps, true_ok, strict=True)])
    machine_time = [r["writes"] + r["readings"] for r in rows]
    per_write = [r["compute_s"] / max(r["writes"], 1) for r in rows]
    return {
        "method": method,
        # `success_rate` (kept for older reports) is the true success rate
        "success_rate": float(np.mean(true_ok)),
        "true_success_rate": float(np.mean(true_ok)),
        "measured_success_rate": float(np.mean([r["success"] for r in rows])),
        "false_success_rate": float(np.mean([r["success"] and not r["true_success"] for r in rows])),
        "mean_steps_solved": float(solved.mean()) if solved.size else None,
        "std_steps_solved": float(solved.std()) if solved.size else None,
        "median_steps": float(np.median(all_steps)) if np.isfinite(np.median(all_steps)) else None,
        "max_steps_solved": int(solved.max()) if solved.size else None,
        "within_50": float(np.mean(all_steps <= 50)),
        "median_writes": _median([r["writes"] for r in rows]),
        "median_readings": _median([r["readings"] for r in rows]),
        "median_machine_time": _median(machine_time),
        "median_compute_s_per_write": _median(per_write),
        "steps": steps,
        "writes": [r["writes"] for r in rows],
        "readings": [r["readings"] for r in rows],
        "true_final_intensity": [r["true_final_intensity"] for r in rows],
        "reported_success": [r["success"] for r in rows],
        "wall_s": wall,
    }


def command_line(n_starts: int, seed: int, max_evals: int, noise: float, methods: Sequence[str], env: str,
                 lag: float, success_off: bool, success_options: dict[str, Any], params: dict[str, Any]) -> str:
    return (
        f"beamtune bench corrections --env {env} --starts {n_starts} --seed {seed} --max-evals {max_evals}"
        + (f" --noise {noise}" if noise else "") + (f" --lag {lag}" if lag else "")
        + (" --success off" if success_off else "")
        + "".join(f" --success-option {k}={json.dumps(v)}" for k, v in success_options.items())
        + "".join(f" --param {k}={json.dumps(v)}" for k, v in params.items())
        + f" --methods {','.join(methods)}"
    )


def run(
    methods: Sequence[str] = METHODS, n_starts: int = 100, seed: int = 0, max_evals: int = 200, noise: float = 0.0,
    on_start: Callable[[str], None] | None = None, env: EnvName = "sim", lag: float = 0.0, success_off: bool = False,
    success_options: dict[str, Any] | None = None, params: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """`success_options` override the machine's `[machines.success]` table (e.g. confidence);
    `params` are keyword options of the methods (e.g. `first_probe`, peak-model's `prior_weight`)."""
    known = (*METHODS, *(m for m in CORRECTION_METHODS if m not in METHODS))
    unknown = [m for m in methods if m not in known]
    if unknown:
        raise ValueError(f"unknown method(s) {', '.join(unknown)}; choose from {', '.join(known)}")
    if env not in ENVS:
        raise ValueError(f"unknown env '{env}'; choose one of {', '.join(ENVS)}")
    success_options, params = dict(success_options or {}), dict(params or {})
    success = None
    if success_off or success_options:
        base = make_bench_env(env, seed, noise, lag).machine.policy.success
        overrides = {**success_options, **({"mode": "off"} if success_off else {})}
        success = base.model_validate({**base.model_dump(), **overrides})
    starts = random_starts(n_starts, seed)
    probe = make_bench_env(env, seed, noise, lag, success)
    return {
        "benchmark": "corrections",
        "command": command_line(n_starts, seed, max_evals, noise, methods, env, lag, success_off, success_options,
                                params),
        "success_options": success_options,
        "params": params,
        "env": env,
        "default_method": DEFAULT_METHOD,
        "success_rule": probe.machine.policy.success.summary(),
        "n_starts": n_starts,
        "seed": seed,
        "max_evals": max_evals,
        "noise": noise,
        "lag": lag,
        "python": platform.python_version(),
        "load_average_before": list(os.getloadavg()),
        "results": [run_method(m, starts, max_evals, seed, noise, on_start, env, lag, success, params)
                    for m in methods],
        "load_average": list(os.getloadavg()),
    }


def write_json(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2) + "\n")
