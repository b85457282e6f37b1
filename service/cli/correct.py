"""`beamtune correct NAME --local`: one correction in-process, the control-room button in one line."""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import typer
from rich.console import Console
from rich.table import Table

from agents.optimizers import OPTIMIZERS, CorrectionResult, CorrectionStep, correct_with_optimizer
from machine_interface.config import get_machine_config, make_env
from service.cli.app import app, machines_path

console = Console()


def result_json(result: CorrectionResult) -> dict[str, Any]:
    """The keys every form of `correct --json` prints (local and, later, through the API)."""
    data = result.to_dict()
    data["trace"] = [{"step": s.step, "state": s.state, "intensity": s.intensity} for s in result.trace]
    return data


def print_result(result: CorrectionResult) -> None:
    verdict = "[green]success[/]" if result.success else "[red]not solved[/]"
    console.print(
        f"{result.method}: {verdict} in {result.steps} steps, intensity "
        f"{result.initial_intensity:.3f} -> {result.final_intensity:.3f} (best {result.best_intensity:.3f})"
    )


@app.command()
def correct(
    ctx: typer.Context,
    machine: str = typer.Argument(..., help="Machine name from the machines file, e.g. fermi-sim."),
    local: bool = typer.Option(False, "--local", help="Run in this process, without a server."),
    optimizer: str = typer.Option("cobyla", "--optimizer", help=f"One of: {', '.join(OPTIMIZERS)}."),
    max_steps: int = typer.Option(100, "--max-steps", min=1, help="Maximal machine evaluations."),
    seed: int = typer.Option(0, "--seed", help="Seed of the simulator's random start and of restarts."),
    as_json: bool = typer.Option(False, "--json", help="Print the result as JSON."),
) -> None:
    """Correct a machine from its present setting."""
    if not local:
        raise typer.BadParameter("only --local is available until the service lands", param_hint="--local")
    if optimizer not in OPTIMIZERS:
        raise typer.BadParameter(f"unknown optimiser '{optimizer}'; choose one of {', '.join(OPTIMIZERS)}")
    config = get_machine_config(machine, machines_path(ctx))
    env = make_env(config)
    try:
        if config.backend.startswith("fermi"):
            # A simulator has no history: put it at a seeded random setting, as if it had drifted.
            env.reset(seed=seed)
        table = Table("step", "state (normalised)", "intensity")

        def show(step: CorrectionStep) -> None:
            if not as_json:
                table.add_row(
                    str(step.step), np.array2string(np.asarray(step.state), precision=3), f"{step.intensity:.4f}"
                )

        result = correct_with_optimizer(env, optimizer, max_evals=max_steps, seed=seed, on_step=show)
    finally:
        env.machine.close()
    if as_json:
        typer.echo(json.dumps(result_json(result)))
    else:
        console.print(table)
        print_result(result)
    if not result.success:
        raise typer.Exit(1)
