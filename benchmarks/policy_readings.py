"""Benchmark: what confirmation costs a trained policy on the noise-free simulator
(benchmarks/decisions/012-peak-model-default-optimiser.md).

Reproduce: `python -m benchmarks.policy_readings --json benchmarks/results/policy_readings.json`
Trains the demo's NAF2 (`make_agent("naf2", seed=1)`, 800 real steps under the verification
protocol, as `beamtune demo --seed 0`), then corrects from 100 seeded random starts with
`correct_with_policy` and counts the backend's own objective reads and actuator writes per
correction (by wrapping the simulator, so the same script measures any version of the code).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from pathlib import Path
from typing import Any

import numpy as np

from agents.evaluation import FINAL_SEED, VerificationCallback, random_starts
from agents.optimizers import correct_with_policy
from agents.registry import make_agent
from machine_interface.config import FermiSimConfig, make_env


def run(n_starts: int = 100, seed: int = 0, budget: int = 800) -> dict[str, Any]:
    import torch

    torch.manual_seed(seed)
    torch.set_num_threads(1)
    env = make_env(FermiSimConfig(name="fermi-sim"))
    env.reset(seed=seed)
    verifier = VerificationCallback(make_env(FermiSimConfig(name="fermi-sim")))
    agent = make_agent("naf2", seed=seed + 1)
    agent.learn(env, budget, verifier)
    sim = env.machine.inner
    counts = {"reads": 0, "writes": 0}
    read, write = sim.read_objective, sim.write_actuators

    def counted_read() -> Any:
        counts["reads"] += 1
        return read()

    def counted_write(values: Any) -> None:
        counts["writes"] += 1
        write(values)

    sim.read_objective = counted_read  # type: ignore[method-assign]
    sim.write_actuators = counted_write  # type: ignore[method-assign]
    rows = []
    for start in random_starts(n_starts, FINAL_SEED):
        env.reset(options={"state": start.tolist()})
        counts.update(reads=0, writes=0)
        result = correct_with_policy(env, agent, max_steps=10)
        rows.append({"steps": result.steps, "reads": counts["reads"], "writes": counts["writes"],
                     "success": bool(result.success)})
    return {
        "benchmark": "policy_readings",
        "command": f"python -m benchmarks.policy_readings --starts {n_starts} --seed {seed} --budget {budget}",
        "steps_to_solve": verifier.steps_to_solve,
        "success_rate": float(np.mean([r["success"] for r in rows])),
        "mean_steps": float(np.mean([r["steps"] for r in rows])),
        "mean_readings": float(np.mean([r["reads"] for r in rows])),
        "mean_writes": float(np.mean([r["writes"] for r in rows])),
        "mean_readings_minus_steps": float(np.mean([r["reads"] - r["steps"] for r in rows])),
        "python": platform.python_version(),
        "load_average": list(os.getloadavg()),
        "rows": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--starts", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--budget", type=int, default=800)
    parser.add_argument("--json", type=Path)
    args = parser.parse_args()
    report = run(args.starts, args.seed, args.budget)
    print(json.dumps({k: v for k, v in report.items() if k != "rows"}))
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
