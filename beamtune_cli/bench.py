"""`beamtune bench corrections`: oracles and classical optimisers on the same seeded starts."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import typer

from beamtune_cli.app import bench_app


def _fmt(value: float | None, spec: str = ".2f") -> str:
    return "-" if value is None else format(value, spec)


def _pairs(items: list[str], option: str) -> dict[str, Any]:
    """KEY=VALUE options; a VALUE that parses as JSON (0.95, true, 3) is taken as such, else as a string."""
    out: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise typer.BadParameter(f"expected KEY=VALUE, got '{item}'", param_hint=option)
        try:
            out[key] = json.loads(value)
        except json.JSONDecodeError:
            out[key] = value
    return out


@bench_app.command("corrections")
def bench_corrections(
    starts: int = typer.Option(100, "--starts", min=1, help="Number of seeded random starts."),
    seed: int = typer.Option(0, "--seed", help="Seed of the random starts and the optimisers."),
    max_evals: int = typer.Option(200, "--max-evals", min=1, help="Budget of machine evaluations per correction."),
    noise: float = typer.Option(0.0, "--noise", min=0.0, help="Relative intensity noise of the simulator."),
    lag: float = typer.Option(0.0, "--lag", min=0.0, max=0.99, help="Fraction of stale read-backs (simulator)."),
    env: str = typer.Option("sim", "--env", help="sim (the simulator) or twin (fitted to the real 2020 data)."),
    success: str = typer.Option("confirm", "--success", help="confirm (the machine's rule) or off (one reading)."),
    success_option: list[str] = typer.Option([], "--success-option",
                                             help="KEY=VALUE of [machines.success], e.g. confidence=0.95; repeatable."),
    param: list[str] = typer.Option([], "--param", help="KEY=VALUE option of the methods, e.g. first_probe=random."),
    methods: str | None = typer.Option(
        None, "--methods",
        help="Comma-separated methods (default: every oracle and optimiser; xopt-bo on request). An unknown name "
        "lists the known ones.",
    ),
    json_path: Path | None = typer.Option(None, "--json", help="Write the report here."),
) -> None:
    """Corrections judged on the truth: true and reported success, false successes, writes and readings."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks import corrections

    console = Console()
    if env not in corrections.ENVS:
        raise typer.BadParameter(f"unknown env '{env}'; choose one of {', '.join(corrections.ENVS)}",
                                 param_hint="--env")
    if success not in ("confirm", "off"):
        raise typer.BadParameter("use 'confirm' or 'off'", param_hint="--success")
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    names = [m.strip() for m in (methods or ",".join(corrections.METHODS)).split(",") if m.strip()]
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                  console=console, transient=True) as bar:
        task = bar.add_task("corrections", total=len(names) * starts)
        try:
            report = corrections.run(names, starts, seed, max_evals, noise,
                                     on_start=lambda method: bar.update(task, advance=1, description=method),
                                     env=env, lag=lag, success_off=success == "off",  # type: ignore[arg-type]
                                     success_options=_pairs(success_option, "--success-option"),
                                     params=_pairs(param, "--param"))
        except (ValueError, TypeError) as exc:
            raise typer.BadParameter(str(exc)) from None
    table = Table(
        "method", "true success", "reported", "false", "steps (true) mean ± std", "median steps", "median writes",
        "median readings", "median machine time", "compute s/write", title=report["command"],
    )
    for r in report["results"]:
        table.add_row(
            r["method"] + (" (default)" if r["method"] == report["default_method"] else ""),
            f"{r['true_success_rate']:.0%}",
            f"{r['measured_success_rate']:.0%}",
            f"{r['false_success_rate']:.0%}",
            f"{_fmt(r['mean_steps_solved'])} ± {_fmt(r['std_steps_solved'])}",
            _fmt(r["median_steps"], ".1f"),
            _fmt(r["median_writes"], ".1f"),
            _fmt(r["median_readings"], ".1f"),
            _fmt(r["median_machine_time"], ".1f"),
            _fmt(r["median_compute_s_per_write"], ".4f"),
        )
    console.print(table)
    console.print(report["success_rule"])
    if json_path is not None:
        corrections.write_json(report, json_path)
        console.print(f"wrote {json_path}")
    elif not console.is_terminal:
        typer.echo(json.dumps({k: v for k, v in report.items() if k != "results"}))
