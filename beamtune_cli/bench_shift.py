"""`beamtune bench shift`: a simulated shift through the service's own parts, four strategies
(benchmarks/shift.py; benchmarks/decisions/036-shift-bench-first-run.md)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from beamtune_cli.app import bench_app
from beamtune_cli.bench import _pairs


@bench_app.command("shift")
def bench_shift(
    env: str = typer.Option("twin", "--env", help="twin (fitted to the 2020 data) or sim (the simulator)."),
    regime: str = typer.Option("day", "--regime", help="Drift on the machine's clock: day, month (a month "
                               "compressed into the shift) or none."),
    hours: float = typer.Option(24.0, "--hours", min=0.01, help="Length of the shift, simulated hours."),
    seed: int = typer.Option(0, "--seed", help="Seed of the machine, the trips and the trainings."),
    strategies: str = typer.Option(",".join(("no-policy", "trained-once", "warm-retrain", "cold-retrain")),
                                   "--strategies", help="Comma-separated strategies, run one after the other."),
    algorithm: str = typer.Option("me-trpo", "--algorithm", help="Algorithm of the trainings."),
    param: list[str] = typer.Option([], "--param", help="KEY=VALUE parameter of the algorithm; repeatable."),
    initial_budget: int = typer.Option(300, "--initial-budget", min=1, help="Real steps of the first training."),
    warm_budget: int = typer.Option(50, "--warm-budget", min=1, help="Real steps of a warm re-training."),
    cold_budget: int = typer.Option(300, "--cold-budget", min=1, help="Real steps of a re-training from scratch."),
    stored_data_last: int | None = typer.Option(
        None, "--stored-data-last", min=1,
        help="A warm re-training learns from only the latest N stored transitions (default: all)."),
    trigger_corrections: int | None = typer.Option(
        None, "--trigger-corrections", min=1,
        help="Also re-train when the median machine time of this many corrections is above --trigger-machine-time."),
    trigger_machine_time: float | None = typer.Option(
        None, "--trigger-machine-time", min=1.0, help="Writes + readings per correction."),
    cron: str = typer.Option("0 */8 * * *", "--cron", help="Re-training schedule (UTC of the simulated clock)."),
    verify_episodes: int | None = typer.Option(
        None, "--verify-episodes", min=1,
        help="Episodes of the pipeline's verifications (default: a schedule's, 20; 20 confirmed promote)."),
    fault_every_min: float = typer.Option(30.0, "--fault-every-min", min=0.1,
                                          help="Mean simulated minutes between injector trips."),
    correct_max_steps: int = typer.Option(100, "--correct-max-steps", min=1, help="Budget of a correction."),
    hand_over_after: int = typer.Option(10, "--hand-over-after", min=0,
                                        help="A policy's correction hands over to the default optimiser after "
                                             "this many steps without a confirmed success (0: never)."),
    on_training: str = typer.Option("preempt", "--on-training",
                                    help="A trip during a training: preempt (pause it) or queue (after it)."),
    threads: int = typer.Option(1, "--threads", min=1, help="Torch threads."),
    json_path: Path | None = typer.Option(None, "--json", help="Write the report here."),
    png_path: Path | None = typer.Option(None, "--png", help="The plot over the shift (default: beside --json)."),
    workdir: Path | None = typer.Option(None, "--workdir", help="Keep the stores here (default: a temp dir)."),
) -> None:
    """Corrections, re-trainings and promotions over a seeded shift, each made and run by the service."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks import shift

    console = Console()
    names = tuple(s.strip() for s in strategies.split(",") if s.strip())
    unknown = [s for s in names if s not in shift.STRATEGIES]
    if unknown:
        raise typer.BadParameter(f"unknown strategy '{unknown[0]}'; choose from {', '.join(shift.STRATEGIES)}",
                                 param_hint="--strategies")
    if env not in shift.ENVS:
        raise typer.BadParameter(f"choose one of {', '.join(shift.ENVS)}", param_hint="--env")
    if regime not in shift.REGIMES:
        raise typer.BadParameter(f"choose one of {', '.join(shift.REGIMES)}", param_hint="--regime")
    if on_training not in ("preempt", "queue"):
        raise typer.BadParameter("use 'preempt' or 'queue'", param_hint="--on-training")
    from service.scheduler import cron_problem

    problem = cron_problem(cron)
    if problem:
        raise typer.BadParameter(problem, param_hint="--cron")
    if (trigger_corrections is None) != (trigger_machine_time is None):
        raise typer.BadParameter("give --trigger-corrections and --trigger-machine-time together",
                                 param_hint="--trigger-corrections")
    config = shift.ShiftConfig(env=env, regime=regime, hours=hours, seed=seed, algorithm=algorithm,
                               params=_pairs(param, "--param"), initial_budget=initial_budget,
                               warm_budget=warm_budget, cold_budget=cold_budget,
                               stored_data_last=stored_data_last, trigger_corrections=trigger_corrections,
                               trigger_machine_time=trigger_machine_time, cron=cron,
                               verify_episodes=verify_episodes or shift.DEFAULT_VERIFY_EPISODES,
                               fault_every_s=fault_every_min * 60,
                               correct_max_steps=correct_max_steps, hand_over_after=hand_over_after,
                               on_training=on_training, threads=threads)
    report = shift.run(config, names, workdir=workdir, log=console.log,
                       partial=json_path.with_suffix(".partial.json") if json_path is not None else None)
    table = Table("strategy", "corrections", "confirmed true", "median machine time", "re-training steps",
                  "re-trainings", "promotions", "pre-emptions", "wall s", title=report["command"])
    for r in report["strategies"]:
        rate = r["confirmed_true_success_rate"]
        table.add_row(r["name"], str(r["corrections"]), "-" if rate is None else f"{rate:.2f}",
                      "-" if r["median_machine_time"] is None else f"{r['median_machine_time']:.1f}",
                      str(r["training_real_steps"]), str(r["retrainings"]), str(r["promotions"]),
                      str(r["preemptions"]), f"{r['wall_s']:.0f}")
    console.print(table)
    console.print(report["targets"])
    if json_path is not None:
        shift.write_json(report, json_path)
        console.print(f"wrote {json_path}")
    png = png_path or (json_path.with_suffix(".png") if json_path is not None else None)
    if png is not None:
        shift.plot(report, png)
        console.print(f"wrote {png}")
    if json_path is None and not console.is_terminal:
        typer.echo(json.dumps({"strategies": [{k: r[k] for k in ("name", "corrections", "confirmed_true_success_rate",
                                                                  "median_machine_time", "training_real_steps")}
                                              for r in report["strategies"]]}))
