"""`bench chaos` as a command: a short soak with a reduced fault set writes a report with every key,
and leaves none of the processes it started behind. Whether the soak's targets are met is the
soak's finding (benchmarks/decisions/045-chaos-soak.md), not this test's."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import psutil
import pytest

from tests.ux.conftest import ROOT

pytestmark = pytest.mark.slow  # a private PostgreSQL (initdb) and Redis (redis-server), a whole stack

KEYS = {"command", "seed", "cpu_model", "load_avg_before", "load_avg_after", "git_commit", "lease_s", "faults",
        "corrections", "stalls_after_last_outage", "scheduler_alive_at_end", "schedule_fired",
        "tango_log_vs_audit", "http", "run_statuses_at_end", "met", "processes"}


def test_a_short_soak_reports_every_key_and_cleans_up(tmp_path: Path) -> None:
    out = tmp_path / "chaos.json"
    done = subprocess.run(
        [sys.executable, "-m", "beamtune_cli", "bench", "chaos", "--minutes", "0.35", "--faults", "pause,redis,storm",
         "--drain", "15", "--seed", "3", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=900,
        env={**{k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}, "PYTHONPATH": str(ROOT)})
    assert out.exists(), done.stderr[-3000:]
    report = json.loads(out.read_text())
    assert "error" not in report, report.get("error")
    assert done.returncode == 0, done.stderr[-3000:]
    assert set(report) >= KEYS, sorted(KEYS - set(report))
    assert [f["fault"] for f in report["faults"]].count("redis") == 1 and len(report["faults"]) == 3
    assert set(report["stalls_after_last_outage"]) == {"chaos-sim", "chaos-tango"}
    assert report["corrections"]["requested"] >= 1 and report["http"]["requests"] > 0
    assert report["processes"]["started"] >= 8 and report["processes"]["left_running"] == []
    for pid in report["processes"]["pids"]:  # gone, whatever `left_running` says of their groups
        assert not psutil.pid_exists(pid) or psutil.Process(pid).status() == psutil.STATUS_ZOMBIE, pid
