"""`beamtune bench service`: replay store and API throughput on PostgreSQL (JSON in benchmarks/results/)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from service.cli.app import bench_app


@bench_app.command("service")
def bench_service(
    pg: Annotated[str, typer.Option("--pg", envvar="BEAMTUNE_BENCH_PG",
                                    help="PostgreSQL admin URL (a scratch database is created and dropped).")]
    = "postgresql://postgres@127.0.0.1:5432/test",
    online: Annotated[int, typer.Option(min=10, help="Transitions inserted one commit each.")] = 2000,
    bulk: Annotated[int, typer.Option(min=100, help="Transitions bulk-imported, then loaded.")] = 100_000,
    clients: Annotated[int, typer.Option(min=1, max=1000, help="Concurrent API pollers.")] = 50,
    seconds: Annotated[float, typer.Option(min=1, help="Polling duration.")] = 10.0,
    seed: Annotated[int, typer.Option(help="Seed of the synthetic transitions.")] = 0,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Online inserts, bulk import, loading 100k transitions, and API polling with many clients."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks.service_bench import TARGETS, run

    report = run(pg, online=online, bulk=bulk, clients=clients, seconds=seconds, seed=seed)
    table = Table("measure", "value", "target", "met", title=report["command"])
    rows = [
        ("online inserts (1 commit each)", f"{report['online']['per_s']:.0f}/s", f">= {TARGETS['online_per_s']}/s",
         "online_per_s"),
        ("  same, flush deferred (durable_commits=false)", f"{report['online']['async_flush_per_s']:.0f}/s",
         f">= {TARGETS['online_per_s']}/s", "online_async_flush_per_s"),
        ("bulk import", f"{report['bulk']['bulk_per_s']:.0f}/s", f">= {TARGETS['bulk_per_s']}/s", "bulk_per_s"),
        (f"load {report['bulk']['transitions']}", f"{report['bulk']['load_median_s']:.3f} s",
         f"<= {TARGETS['load_100k_s']} s", "load_100k_s"),
        (f"API polling, {clients} clients", f"{report['api']['req_per_s']:.0f} req/s",
         f">= {TARGETS['api_req_per_s']}/s", "api_req_per_s"),
        ("API p99 latency", f"{report['api']['p99_ms']:.1f} ms", f"<= {TARGETS['api_p99_ms']} ms", "api_p99_ms"),
    ]
    for label, value, target, key in rows:
        table.add_row(label, value, target, "yes" if report["met"][key] else "no")
    Console().print(table)
    Console().print(f"recorder path on fermi-sim: {report['online']['recorder_steps_per_s']:.0f} steps/s; "
                    f"load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2) + "\n")
