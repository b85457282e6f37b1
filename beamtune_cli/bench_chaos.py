"""`beamtune bench chaos`: the deployed service on this machine under a seeded fault schedule
(benchmarks/chaos.py; benchmarks/decisions/045-chaos-soak.md)."""

from __future__ import annotations

import json
import shlex
import sys
from pathlib import Path

import typer

from beamtune_cli.app import bench_app


@bench_app.command("chaos")
def bench_chaos(
    minutes: float = typer.Option(10.0, "--minutes", min=0.25, max=240,
                                  help="Length of the fault window (start-up and the drain come on top)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the fault schedule and of the client's requests."),
    faults: str = typer.Option("pause,kill,redis,redis,postgres,postgres,storm", "--faults",
                               help="Comma-separated faults, each once per mention: pause, kill, redis, postgres, "
                                    "storm."),
    drain: float = typer.Option(90.0, "--drain", min=5, max=1800,
                                help="Longest wait, seconds, for the queue to drain after the window."),
    keep_logs: Path | None = typer.Option(None, "--keep-logs", help="Copy every process's log here."),
    json_path: Path | None = typer.Option(None, "--json", help="Write the report here."),
) -> None:
    """2 APIs, 3 workers, the scheduler, a simulated and a TANGO machine, a private PostgreSQL and Redis;
    SIGSTOP/SIGKILL of busy workers, Redis and PostgreSQL restarts, a resume storm; judged afterwards."""
    from benchmarks import chaos

    try:
        kinds = chaos.parse_faults(faults)
    except ValueError as exc:
        raise typer.BadParameter(str(exc), param_hint="--faults") from None
    command = "beamtune " + " ".join(shlex.quote(a) for a in sys.argv[1:])
    report = chaos.run(minutes, seed, kinds, drain, command=command, keep=keep_logs)
    text = json.dumps(report, indent=1, default=str)
    if json_path is not None:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(text + "\n")
        typer.echo(f"wrote {json_path}")
    else:
        typer.echo(text)
    if "error" in report:
        typer.echo(f"the soak stopped early: {report['error']}", err=True)
        raise typer.Exit(1)
    for name, met in report["met"].items():
        typer.echo(f"{'met   ' if met else 'FAILED'} {name}")
