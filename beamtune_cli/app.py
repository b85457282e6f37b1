"""The Typer application object and the options every command shares."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import typer

app = typer.Typer(
    name="beamtune",
    help="Beamtune: keep an accelerator tuned with sample-efficient RL agents.",
    no_args_is_help=True,
    pretty_exceptions_enable=False,
    add_completion=False,
)
bench_app = typer.Typer(help="Reproducible benchmarks (JSON results in benchmarks/results/).", no_args_is_help=True)
app.add_typer(bench_app, name="bench")


@dataclass
class CliState:
    machines: Path | None = None


@app.callback()
def _global_options(
    ctx: typer.Context,
    machines: Path | None = typer.Option(
        None, "--machines", envvar="BEAMTUNE_MACHINES", help="Machines file (TOML); default: the built-in fermi-sim."
    ),
    log_json: bool = typer.Option(
        False, "--log-json", envvar="BEAMTUNE_LOG_JSON", help="Log one JSON object per line (run id, machine)."
    ),
    log_level: str = typer.Option("INFO", "--log-level", envvar="BEAMTUNE_LOG_LEVEL", help="Root log level."),
) -> None:
    from service import logs

    logs.configure(json_lines=log_json, level=log_level)
    ctx.obj = CliState(machines=machines)


def machines_path(ctx: typer.Context) -> Path | None:
    state = ctx.find_root().obj
    return state.machines if isinstance(state, CliState) else None
