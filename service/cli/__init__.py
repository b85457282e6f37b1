"""The `beamtune` command line. Each module registers its commands on `app`."""

from __future__ import annotations

import sys

from machine_interface.errors import ConfigError, MachineError
from service.cli import (  # noqa: F401  (registers commands)
    bench,
    bench_model,
    bench_pendulum,
    bench_sample_efficiency,
    bench_service,
    client_commands,
    correct,
    demo,
    keys,
    plot,
    service_commands,
    twin,
)
from service.cli.app import app


def main() -> None:
    """Console entry point: expected failures end with one line and exit code 2, never a traceback."""
    try:
        app()
    except (ConfigError, MachineError, ValueError) as exc:
        print(f"beamtune: error: {exc}", file=sys.stderr)
        sys.exit(2)
