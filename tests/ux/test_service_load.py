"""`bench service`'s pieces on a real server: `serve --workers 2` and the load generator's counts."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from service import auth
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run
from tests.databases import migrated_sqlite
from tests.ux.conftest import ROOT
from tests.ux.test_cli_client import _first_line, _free_port

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out


def _load(*args: str) -> dict:
    out = subprocess.run([sys.executable, "-m", "benchmarks.service_load", *args], capture_output=True, text=True,
                         timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_two_uvicorn_workers_and_the_load_generator(tmp_path: Path) -> None:
    url = migrated_sqlite(tmp_path / 'load.db')
    with make_sessionmaker(make_engine(url))() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="naf2", budget=10, status="running",
                  progress={"steps": 3})
        session.add(run)
        session.commit()
        _, key = auth.create_key(session, "viewer", "viewer")
        run_id = run.id
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, BEAMTUNE_REDIS_URL="redis://127.0.0.1:6379/0",
               BEAMTUNE_QUEUE_PREFIX=f"load-{os.getpid()}", BEAMTUNE_STALE_AFTER_S="3600",
               BEAMTUNE_DB_DEADLINE_S="10")  # a loaded shared PostgreSQL, not the deadline, is tested here
    port = _free_port()
    server = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "serve", "--port", str(port), "--workers", "2"],
                              env=env, cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        assert "(2 workers;" in _first_line(server, "API ready")
        paths = ["--path", f"/api/v1/runs/{run_id}", "--path", "/api/v1/machines/fermi-sim/state"]
        closed = _load("closed", "--port", str(port), *paths, "--key", key, "--clients", "4", "--seconds", "1")
        assert closed["errors"] == 0 and closed["requests"] > 10 and closed["p99_ms"] > 0
        opened = _load("open", "--port", str(port), *paths, "--key", key, "--rate", "40", "--seconds", "2",
                       "--warmup", "0.5", "--stream-path", f"/api/v1/runs/{run_id}/events", "--streams", "3")
        assert opened["errors"] == 0 and 40 <= opened["requests"] <= 130  # Poisson at 40/s for 2 s
        assert opened["sse"] == {"streams": 3, "opened": 3, "events": opened["sse"]["events"]}
        assert opened["sse"]["events"] >= 3 and opened["by_path"]["/api/v1/machines/fermi-sim/state"]["requests"] > 0
        refused = _load("closed", "--port", str(port), *paths, "--key", "bt_wrong", "--clients", "2", "--seconds", "1")
        assert refused["errors"] == refused["requests"] > 0  # a 401 is an error, not a served request
    finally:
        server.terminate()
        server.wait(20)
