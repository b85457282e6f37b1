"""`beamtune bench sample-efficiency`: real steps to a 100 % verification, several algorithms in one run."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Annotated, Any

import typer

from beamtune_cli.app import bench_app

if TYPE_CHECKING:
    from benchmarks.sample_efficiency import SeedResult


def _fail(message: str) -> None:
    print(f"beamtune: error: {message}", file=sys.stderr)
    raise typer.Exit(2)


def _parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        _fail(f"--seeds must be a comma-separated list of integers, got {text!r}")
    if not seeds:
        _fail("--seeds needs at least one seed")
    return seeds


def _parse_params(items: list[str]) -> dict[str, Any]:
    """KEY=VALUE pairs; VALUE is read as JSON when it parses (numbers, lists, true), else as a string."""
    params: dict[str, Any] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            _fail(f"--param expects KEY=VALUE, got {item!r}")
        try:
            params[key] = json.loads(value)
        except json.JSONDecodeError:
            params[key] = value
    return params


def _fmt(value: float | None, digits: int = 2) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


@bench_app.command("sample-efficiency")
def sample_efficiency(
    algo: Annotated[
        str, typer.Option("--algo", help="Algorithm(s), comma-separated: registry names, sb3-td3, sb3-sac, oracle.")
    ] = "naf2",
    seeds: Annotated[str, typer.Option("--seeds", help="Comma-separated seeds.")] = "0,1,2,3,4",
    budget: Annotated[int, typer.Option("--budget", min=1, help="Real training steps per seed at most.")] = 1500,
    noise: Annotated[
        float, typer.Option("--noise", min=0.0, help="Relative intensity noise of the simulator (0.03 at FERMI).")
    ] = 0.0,
    lag: Annotated[
        float, typer.Option("--lag", min=0.0, max=0.99, help="Fraction of stale read-backs (0.3 at FERMI).")
    ] = 0.0,
    env: Annotated[
        str, typer.Option("--env", help="sim (fermi_sim, --noise/--lag apply) or twin (fitted to July 2020 data).")
    ] = "sim",
    eval_every: Annotated[int, typer.Option("--eval-every", min=1, help="Real steps between verifications.")] = 50,
    param: Annotated[
        list[str] | None, typer.Option("--param", help="Agent parameter KEY=VALUE (repeatable; registry algorithms).")
    ] = None,
    threads: Annotated[int, typer.Option("--threads", min=1, help="Torch CPU threads (the targets are for 2).")] = 2,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the results as JSON here.")] = None,
    plot_path: Annotated[Path | None, typer.Option("--plot", help="Write the learning curves as PNG here.")] = None,
) -> None:
    """Train each algorithm on the simulated FERMI under the verification protocol; report steps to solve."""
    from pydantic import ValidationError
    from rich.console import Console
    from rich.table import Table

    from benchmarks.sample_efficiency import ENVS, known_algorithms, plot_learning_curves, run_benchmark, write_json

    algos = [name.strip() for name in algo.split(",") if name.strip()]
    known = known_algorithms()
    for name in algos:
        if name not in known:
            _fail(f"unknown algorithm '{name}'; known: {', '.join(known)}")
    if not algos:
        _fail("--algo needs at least one algorithm")
    if env not in ENVS:
        _fail(f"unknown env '{env}'; choose one of {', '.join(ENVS)}")
    seed_list = _parse_seeds(seeds)
    params = _parse_params(param or [])
    console = Console()

    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    bar = Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                   console=console, transient=True)
    task = bar.add_task("seeds", total=len(algos) * len(seed_list))

    def on_seed(name: str, result: SeedResult) -> None:
        bar.advance(task)
        console.print(
            f"  {name} seed {result.seed}: steps_to_solve={result.steps_to_solve} "
            f"final success {result.final_success_rate:.2f} (measured {result.final_measured_success_rate:.2f}) "
            f"length {result.final_mean_episode_length:.2f} "
            f"train {result.train_wall_s:.1f} s"
        )

    runs: list[dict[str, Any]] = []
    bar.start()
    for name in algos:
        where = "the FERMI twin" if env == "twin" else f"noise {noise}, lag {lag}"
        console.print(f"[bold]{name}[/bold]: seeds {seed_list}, budget {budget}, {where}")
        try:
            runs.append(run_benchmark(name, seed_list, budget, noise, lag, eval_every, params, threads, on_seed, env))
        except ValidationError as exc:
            from agents.registry import ALGORITHMS, config_class
            from machine_interface.suggest import config_error

            errors = exc.errors()
            loc, msg = (config_error(config_class(name), errors) if name in ALGORITHMS
                        else (tuple(errors[0]["loc"]), errors[0]["msg"]))
            _fail(f"{name}: parameter '{'.'.join(map(str, loc))}': {msg}")
        except ValueError as exc:
            _fail(str(exc))

    bar.stop()
    title = "FERMI twin (" if env == "twin" else f"simulated FERMI (noise {noise}, lag {lag}, "
    table = Table(title=f"Sample efficiency, {title}budget {budget})")
    for column in ("algo", "solved", "steps (min-max)", "success (min)", "measured", "length", "machine time",
                   "train s"):
        table.add_column(column, justify="right")
    for run in runs:
        table.add_row(
            run["algo"],
            f"{run['solved_fraction']:.0%}",
            f"{_fmt(run['median_steps_to_solve'], 0)} ({_fmt(run['min_steps_to_solve'], 0)}-"
            f"{_fmt(run['max_steps_to_solve'], 0)})",
            f"{run['median_final_success_rate']:.2f} ({run['min_final_success_rate']:.2f})",
            f"{run['median_final_measured_success_rate']:.2f}",
            f"{run['median_final_mean_episode_length']:.2f}",
            _fmt(run["median_final_machine_time"], 1),
            f"{run['median_train_wall_s']:.1f}",
        )
    console.print(table)
    rule = runs[0]["success_rule"]
    console.print("machine time: writes + readings of one final-check correction (median); "
                  f"success rule: {rule['mode']}, confidence {rule['confidence']}")
    console.print(
        f"time-optimal oracle: {_fmt(runs[0]['oracle_mean_episode_length'])} steps; torch {runs[0]['torch_version']}, "
        f"{runs[0]['torch_threads']} threads; load average {runs[-1]['load_average_after'][0]:.2f}"
    )
    if json_path is not None:
        write_json(runs, json_path)
        console.print(f"JSON: {json_path}")
    if plot_path is not None:
        plot_learning_curves(runs, plot_path)
        console.print(f"plot: {plot_path}")
