"""The `beamtune` command line. Each module registers its commands on `app`.

The modules import only typer at their top; what a command needs (numpy, torch, SQLAlchemy, the
machines) it imports when it runs, so `--help` and the client commands start in a fraction of a
second (benchmarks/cli_startup.py measures it)."""

from __future__ import annotations

import sys

from beamtune_cli import (  # noqa: F401  (registers commands)
    bench,
    bench_chaos,
    bench_model,
    bench_pendulum,
    bench_sample_efficiency,
    bench_service,
    bench_shift,
    client_commands,
    correct,
    demo,
    keys,
    plot,
    service_commands,
    twin,
)
from beamtune_cli.app import app


def main() -> None:
    """Console entry point: expected failures end with one line and exit code 2, never a traceback."""
    try:
        app()
    except Exception as exc:
        if not isinstance(exc, _expected_errors()):
            raise
        print(f"beamtune: error: {exc}", file=sys.stderr)
        sys.exit(2)


def _expected_errors() -> tuple[type[Exception], ...]:
    """ValueError, and the machine errors if a command imported them (a machine error cannot come from a
    command that did not: importing them up front would load the machine stack into every command)."""
    errors = sys.modules.get("machine_interface.errors")
    return (ValueError,) if errors is None else (ValueError, errors.ConfigError, errors.MachineError)
