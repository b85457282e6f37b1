"""`beamtune bench corrections`: oracles and classical optimisers on the same seeded starts."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.console import Console
from rich.table import Table

from benchmarks import corrections
from service.cli.app import bench_app

console = Console()


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


@bench_app.command("corrections")
def bench_corrections(
    starts: int = typer.Option(100, "--starts", min=1, help="Number of seeded random starts."),
    seed: int = typer.Option(0, "--seed"),
    max_evals: int = typer.Option(200, "--max-evals", min=1, help="Budget of machine evaluations per correction."),
    noise: float = typer.Option(0.0, "--noise", min=0.0, help="Relative intensity noise of the simulator."),
    methods: str = typer.Option(",".join(corrections.METHODS), "--methods", help="Comma-separated methods."),
    json_path: Path | None = typer.Option(None, "--json", help="Write the report here."),
) -> None:
    """Machine evaluations to 95 % intensity: time-optimal and straight-line oracles, COBYLA, Nelder-Mead, Powell."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    names = [m.strip() for m in methods.split(",") if m.strip()]
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("corrections", total=len(names) * starts)
        report = corrections.run(names, starts, seed, max_evals, noise,
                                 on_start=lambda method: bar.update(task, advance=1, description=method))
    table = Table(
        "method", "success", "steps (solved) mean ± std", "median", "max", "within 50", title=report["command"]
    )
    for r in report["results"]:
        table.add_row(
            r["method"],
            f"{r['success_rate']:.0%}",
            f"{_fmt(r['mean_steps_solved'])} ± {_fmt(r['std_steps_solved'])}",
            _fmt(r["median_steps"], ".1f"),
            str(r["max_steps_solved"]),
            f"{r['within_50']:.0%}",
        )
    console.print(table)
    if json_path is not None:
        corrections.write_json(report, json_path)
        console.print(f"wrote {json_path}")
    elif not console.is_terminal:
        typer.echo(json.dumps({k: v for k, v in report.items() if k != "results"}))
