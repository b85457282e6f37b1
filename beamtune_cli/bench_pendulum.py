"""`beamtune bench pendulum`: the paper's appendix Pendulum-v1 benchmark with observation noise."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from beamtune_cli.app import bench_app
from beamtune_cli.bench_sample_efficiency import _fail, _parse_params, _parse_seeds


@bench_app.command("pendulum")
def pendulum(
    algo: Annotated[str, typer.Option("--algo", help="naf, naf2, ae-dyna-sac or me-trpo.")] = "naf2",
    seeds: Annotated[str, typer.Option("--seeds", help="Comma-separated seeds.")] = "0",
    budget: Annotated[int, typer.Option("--budget", min=1, help="Training steps per seed at most.")] = 20_000,
    obs_noise: Annotated[float, typer.Option("--obs-noise", min=0.0, help="Observation noise std.")] = 0.05,
    eval_every: Annotated[int, typer.Option("--eval-every", min=1, help="Steps between the 10 test episodes.")] = 500,
    param: Annotated[list[str] | None, typer.Option("--param", help="Agent parameter KEY=VALUE (repeatable).")] = None,
    threads: Annotated[int, typer.Option("--threads", min=1, help="Torch CPU threads.")] = 1,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON here.")] = None,
) -> None:
    """Steps until the mean return of 10 test episodes exceeds -200 (paper: ~10 000 for NAF2, noise 0.05)."""
    from pydantic import ValidationError

    from benchmarks.pendulum import run_pendulum_benchmark

    try:
        result = run_pendulum_benchmark(
            algo, _parse_seeds(seeds), budget, obs_noise, eval_every, _parse_params(param or []), threads
        )
    except ValidationError as exc:
        _fail(f"{algo}: {exc.errors()[0]['loc']}: {exc.errors()[0]['msg']}")
        return
    except (KeyError, ValueError) as exc:
        _fail(str(exc).strip("'\""))
        return
    for run in result["per_seed"]:
        print(f"seed {run['seed']}: steps_to_solve={run['steps_to_solve']} best test return "
              f"{run['best_test_return']:.1f} train {run['train_wall_s']:.1f} s")
    print(f"median steps to solve: {result['median_steps_to_solve']}")
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(result, indent=2))
