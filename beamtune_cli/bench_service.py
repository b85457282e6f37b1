"""`beamtune bench service`: replay store and API under a control room's load on PostgreSQL (JSON in
benchmarks/results/)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from beamtune_cli.app import bench_app


def _ints(text: str, option: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise typer.BadParameter("comma-separated whole numbers", param_hint=option) from None
    if not values or min(values) < 1:
        raise typer.BadParameter("at least one number, each >= 1", param_hint=option)
    return values


def _endpoints(text: str) -> tuple[str, ...]:
    names = tuple(e.strip() for e in text.split(",") if e.strip())
    if not names or not set(names) <= {"run", "state"}:
        raise typer.BadParameter("comma-separated, from: run, state", param_hint="--endpoints")
    return names


@bench_app.command("service")
def bench_service(
    pg: Annotated[str, typer.Option("--pg", envvar="BEAMTUNE_BENCH_PG",
                                    help="PostgreSQL admin URL (a scratch database is created and dropped).")]
    = "postgresql://postgres@127.0.0.1:5432/test",
    redis_url: Annotated[str, typer.Option("--redis", envvar="BEAMTUNE_BENCH_REDIS",
                                           help="Redis for the service's queues (keys under a bench- prefix).")]
    = "redis://127.0.0.1:6379/0",
    online: Annotated[int, typer.Option(min=10, help="Transitions inserted one commit each.")] = 2000,
    bulk: Annotated[int, typer.Option(min=100, help="Transitions bulk-imported, then loaded.")] = 100_000,
    store: Annotated[bool, typer.Option(help="Also measure the replay store (inserts, bulk import, load).")] = True,
    workers: Annotated[str, typer.Option(help="uvicorn worker counts for the throughput sweep, e.g. 1,2.")] = "1,2",
    concurrency: Annotated[str, typer.Option(help="Closed-loop client counts to sweep, e.g. 4,8,16,32,64.")]
    = "4,8,16,32,64",
    seconds: Annotated[float, typer.Option(min=1, help="Seconds per closed-loop level.")] = 5.0,
    rate: Annotated[float, typer.Option(min=1, help="Open-loop arrival rate, requests/s (Poisson).")] = 200.0,
    streams: Annotated[int, typer.Option(min=0, help="SSE streams held open during the open-loop run.")] = 20,
    open_seconds: Annotated[float, typer.Option(min=2, help="Seconds of the open-loop run.")] = 20.0,
    endpoints: Annotated[str, typer.Option(
        help="The GETs polled in turn: run (GET /runs/{id}), state (GET /machines/fermi-sim/state).")] = "run,state",
    seed: Annotated[int, typer.Option(help="Seed of the synthetic transitions, the arrivals and the training.")] = 0,
    json_path: Annotated[Path | None, typer.Option("--json", help="Write the report here.")] = None,
) -> None:
    """Inserts, bulk import and load; (a) closed-loop API throughput with 1 and 2 uvicorn workers; (b) open-loop
    latency at 200 req/s with 20 SSE streams while a NAF2 training writes; each process's CPU share."""
    from rich.console import Console
    from rich.table import Table

    from benchmarks.service_bench import TARGETS, run

    report = run(pg, online=online, bulk=bulk, workers=_ints(workers, "--workers"),
                 concurrency=_ints(concurrency, "--concurrency"), seconds=seconds, rate=rate, streams=streams,
                 open_seconds=open_seconds, redis_url=redis_url, seed=seed, store=store,
                 endpoints=_endpoints(endpoints))
    table = Table("measure", "value", "target", "met", title=report["command"])
    met = report["met"]
    if store:
        table.add_row("online inserts (1 commit each)", f"{report['online']['per_s']:.0f}/s",
                      f">= {TARGETS['online_per_s']}/s", "yes" if met["online_per_s"] else "no")
        table.add_row("  same, flush deferred", f"{report['online']['async_flush_per_s']:.0f}/s",
                      f">= {TARGETS['online_per_s']}/s", "yes" if met["online_async_flush_per_s"] else "no")
        table.add_row("bulk import", f"{report['bulk']['bulk_per_s']:.0f}/s", f">= {TARGETS['bulk_per_s']}/s",
                      "yes" if met["bulk_per_s"] else "no")
        table.add_row(f"load {report['bulk']['transitions']}", f"{report['bulk']['load_median_s']:.3f} s",
                      f"<= {TARGETS['load_100k_s']} s", "yes" if met["load_100k_s"] else "no")
    for key, value in report["throughput"].items():
        if key.startswith("workers_"):
            table.add_row(f"(a) closed loop, {key.split('_')[1]} uvicorn worker(s)",
                          f"{value['best_req_per_s']:.0f} req/s ({value['best_clients']} clients, p99 "
                          f"{value['best_p99_ms']:.0f} ms)", f">= {TARGETS['api_req_per_s']}/s with 2",
                          "yes" if key == "workers_2" and met["api_req_per_s_2_workers"] else "-" if key != "workers_2"
                          else "no")
    o = report["open_loop"]
    table.add_row(f"(b) open loop {o['rate']:.0f} req/s + {o['sse']['streams']} SSE, training",
                  f"p50 {o['p50_ms']:.1f} ms, p99 {o['p99_ms']:.1f} ms, {o['errors']} errors",
                  f"p99 <= {TARGETS['api_p99_ms']} ms, 0 errors", "yes" if met["open_loop_p99_ms"] else "no")
    console = Console()
    console.print(table)
    console.print(f"(b) CPU, cores: {o['cpu_cores']}; training {o['training']['transitions_per_s']:.1f} "
                  f"transitions/s; load average before {report['load_avg_before']}, after {report['load_avg_after']}")
    if json_path:
        json_path.parent.mkdir(parents=True, exist_ok=True)
        json_path.write_text(json.dumps(report, indent=2) + "\n")
