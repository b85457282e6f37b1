"""Ecosystem bridges: cernml-coi (real package and checker, in .venv-coi) and Xopt (evaluator and BO)."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
from pathlib import Path

import numpy as np
import pytest

from agents.oracles import TimeOptimalOracle
from machine_interface.coi_bridge import CoiOptEnv
from machine_interface.config import FermiSimConfig, make_env
from machine_interface.fermi_sim import FermiSimOptions

ROOT = Path(__file__).resolve().parents[2]
COI_PY = ROOT / ".venv-coi" / "bin" / "python"


def _env(seed: int = 0):  # type: ignore[no-untyped-def]
    return make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(seed=seed)))


def _near_optimum(env, offset: list[float]) -> list[float]:  # type: ignore[no-untyped-def]
    base = env.unwrapped
    return np.clip(base.window.to_state(base.machine.inner.optimum_raw) + offset, 0, 1).tolist()


def test_coi_bridge_in_the_main_environment() -> None:
    """Without cernml (it cannot import under gymnasium 1.x) the bridge is the same object: params and a policy."""
    env = CoiOptEnv(_env())
    env.reset(options={"state": _near_optimum(env, [0.1, -0.1, 0.1, -0.1])})
    x0 = env.get_initial_params()
    assert env.optimization_space.contains(x0) and env.evaluations == 0
    far = env.compute_single_objective(np.clip(x0 + 0.3, 0, 1))
    assert env.evaluations >= 4  # 0.3 needs at least 4 clipped steps of 1/12
    best = env.compute_single_objective(np.asarray(_near_optimum(env, [0, 0, 0, 0])))
    assert best < 0.05 < far
    obs, _ = env.reset(options={"state": _near_optimum(env, [0.1, 0.1, 0, 0])})
    oracle = TimeOptimalOracle(env.unwrapped)
    for _ in range(10):  # GeOFF's RL side: a Beamtune policy on the same env
        obs, _, terminated, _, _ = env.step(oracle.predict(obs)[0])
        if terminated:
            break
    assert terminated


def test_coi_checker_with_real_cernml() -> None:
    if not COI_PY.exists():
        build = subprocess.run(["make", "coi-venv"], cwd=ROOT, capture_output=True, text=True, timeout=300)
        if build.returncode != 0:
            pytest.skip(f"cannot build .venv-coi (make coi-venv): {build.stderr.strip().splitlines()[-1:]}")
    env = {"PYTHONPATH": str(ROOT), "PATH": os.environ.get("PATH", "/usr/bin:/bin"), "OMP_NUM_THREADS": "1"}
    out = subprocess.run([str(COI_PY), str(ROOT / "tests" / "ux" / "coi_check.py")], cwd=ROOT, env=env,
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr[-2000:]
    report = json.loads(out.stdout.strip().splitlines()[-1])
    assert report["check"] == "passed" and report["single_optimizable"] and report["opt_env"]
    assert report["gymnasium"].startswith("0.29") and report["obs_in_space"]
    assert report["final_objective"] < 0.05 < report["initial_objective"]  # GeOFF-style COBYLA found the light


@pytest.mark.skipif(importlib.util.find_spec("xopt") is None, reason="xopt not installed (pip install xopt)")
def test_xopt_evaluator_and_bo_correction() -> None:
    import torch

    from agents.xopt_bridge import MachineEvaluator, correct_with_xopt

    torch.set_num_threads(1)
    env = _env()
    base = env.unwrapped
    env.reset(options={"state": _near_optimum(env, [0.3, 0, 0, 0])})
    evaluator = MachineEvaluator(base, max_evals=5)
    start = base.commanded_state.copy()
    out = evaluator({f"x{i}": v for i, v in enumerate(start + np.array([0.3, 0, 0, 0]))})
    assert evaluator.evals == 1 and out["reached_x0"] == pytest.approx(start[0] + 1 / 12)  # one clipped step
    env.reset(options={"state": _near_optimum(env, [0.06, -0.05, 0.04, 0.05])})
    result = correct_with_xopt(env, max_evals=25, seed=0)
    assert result.success and result.final_intensity > 0.95 and result.steps == len(result.trace) - 1
    steps = np.diff([s.state for s in result.trace], axis=0)
    assert np.all(np.abs(steps) <= 1 / 12 + 1e-9)  # the protocol: every evaluation is one clipped step
