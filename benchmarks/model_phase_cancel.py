"""A cancel in a model-based training's model phase, as an operator sees it through the API
(`python -m benchmarks.model_phase_cancel --seeds 0,1,2 --json F`).

The deployed service (`beamtune serve`, one `beamtune worker`, PostgreSQL and Redis on 127.0.0.1; a
scratch database and a queue prefix of its own) trains AE-DYNA-SAC and ME-TRPO on fermi-sim with an
ensemble fit of many epochs, so that the model phase lasts far longer than the measurement. For each
run: how far apart the run's `progress.updated_at` moved while it ran (polled every 0.1 s), and,
`--in-phase` seconds into the model phase, the seconds from `POST /runs/{id}/cancel` to the run's
`cancelled` status.
Targets: cancel <= 5 s, progress <= 5 s apart.
"""

from __future__ import annotations

import argparse
import datetime as dt
import itertools
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import psycopg

from benchmarks.machine_facts import cpu_model, git_commit
from benchmarks.service_bench import _fresh_database, _serve, _service_env, _stop
from service.auth import create_key
from service.db.engine import make_engine, make_sessionmaker

TARGETS = {"cancel_s": 5.0, "progress_gap_s": 5.0}
ALGORITHMS = ("ae-dyna-sac", "me-trpo")
LONG_FIT = {"model": "ensemble", "max_epochs": 100_000, "patience": 10_000}
SMALL = {
    "ae-dyna-sac": {"net_arch": [32, 32], "initial_steps": 30, "batch_steps": 20, "epoch_steps": 300,
                    "learning_starts": 100, "ensemble": LONG_FIT},
    "me-trpo": {"net_arch": [32, 32], "n_envs": 4, "n_steps": 64, "initial_steps": 30, "batch_steps": 20,
                "epoch_steps": 256, "ensemble": LONG_FIT},
}


def _time(value: str) -> float:
    return dt.datetime.fromisoformat(value).timestamp()


def measure(base: str, key: str, algorithm: str, seed: int, in_phase_s: float) -> dict[str, Any]:
    headers = {"X-API-Key": key}
    with httpx.Client(base_url=f"{base}/api/v1", headers=headers, timeout=30) as client:
        body = {"kind": "train", "machine": "fermi-sim", "algorithm": algorithm, "params": SMALL[algorithm],
                "budget": 500, "seed": seed, "verify_episodes": 0}
        run_id = client.post("/runs", json=body).raise_for_status().json()["id"]
        updates: list[float] = []
        phase_since: float | None = None
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline:
            run = client.get(f"/runs/{run_id}").json()
            stamp = run["progress"].get("updated_at")
            if run["status"] == "running" and stamp and (not updates or _time(stamp) != updates[-1]):
                updates.append(_time(stamp))
            if run["progress"].get("phase") in ("model_fit", "controller"):
                phase_since = phase_since or time.monotonic()
                if time.monotonic() - phase_since >= in_phase_s:
                    break
            time.sleep(0.1)
        else:
            raise RuntimeError(f"run {run_id} never reached its model phase: {run}")
        phase = run["progress"]["phase"]
        asked = time.monotonic()
        client.post(f"/runs/{run_id}/cancel").raise_for_status()
        while (run := client.get(f"/runs/{run_id}").json())["status"] not in ("cancelled", "failed", "succeeded"):
            time.sleep(0.05)
        cancel_s = time.monotonic() - asked
        gaps = [b - a for a, b in itertools.pairwise(updates)]
        return {"algorithm": algorithm, "seed": seed, "run": run_id, "status": run["status"],
                "phase_at_cancel": phase, "stopped_in": run["progress"].get("stopped_in"),
                "cancel_s": round(cancel_s, 2), "progress_updates": len(updates),
                "longest_progress_gap_s": round(max(gaps), 2) if gaps else None}


def run(admin_url: str, redis_url: str, seeds: list[int], in_phase_s: float) -> dict[str, Any]:
    name = f"beamtune_bench_cancel_{os.getpid()}"
    url = _fresh_database(admin_url, name)
    load_before = os.getloadavg()
    env = _service_env(url, redis_url, f"bench-cancel-{os.getpid()}")
    with make_sessionmaker(make_engine(url))() as session:
        _, key = create_key(session, "bench-operator", "operator")
    server, port = _serve(env, 1)
    worker = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "worker", "--queues", "machine"], env=env,
                              stderr=subprocess.DEVNULL)
    try:
        results = [measure(f"http://127.0.0.1:{port}", key, algorithm, seed, in_phase_s) for seed in seeds
                   for algorithm in ALGORITHMS]
    finally:
        _stop(worker)
        _stop(server)
        with psycopg.connect(admin_url, autocommit=True) as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
    cancels = [r["cancel_s"] for r in results]
    gaps = [r["longest_progress_gap_s"] for r in results if r["longest_progress_gap_s"] is not None]
    met = {"cancel_s": all(r["status"] == "cancelled" for r in results) and max(cancels) <= TARGETS["cancel_s"],
           "progress_gap_s": bool(gaps) and max(gaps) <= TARGETS["progress_gap_s"]}
    return {"command": f"python -m benchmarks.model_phase_cancel --seeds {','.join(map(str, seeds))} "
                       f"--in-phase {in_phase_s:g}",
            "commit": git_commit(), "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
            "load_avg_before": load_before, "load_avg_after": os.getloadavg(), "targets": TARGETS,
            "runs": results, "cancel_s_median": statistics.median(cancels), "cancel_s_max": max(cancels),
            "longest_progress_gap_s": max(gaps) if gaps else None, "met": met}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0] if __doc__ else None)
    parser.add_argument("--pg", default=os.environ.get("BEAMTUNE_BENCH_PG", "postgresql://postgres@127.0.0.1:5432/test"))
    parser.add_argument("--redis", default=os.environ.get("BEAMTUNE_BENCH_REDIS", "redis://127.0.0.1:6379/0"))
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--in-phase", type=float, default=20.0, help="seconds into the model phase before the cancel")
    parser.add_argument("--json", type=Path)
    args = parser.parse_args(argv)
    report = run(args.pg, args.redis, [int(s) for s in args.seeds.split(",")], args.in_phase)
    text = json.dumps(report, indent=1)
    if args.json:
        args.json.write_text(text + "\n")
    print(text)


if __name__ == "__main__":
    main()
