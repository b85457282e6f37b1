"""Fixtures for the control-room tests: a migrated SQLite database, keys of each role, and a
real uvicorn server for the browser and fuzz tests."""

from __future__ import annotations

import contextlib
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from fastapi.testclient import TestClient

from service import auth
from service.api.app import create_app
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.settings import AuthSettings, Settings
from tests.databases import migrated_sqlite


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    return migrated_sqlite(tmp_path / "beamtune.db")


@pytest.fixture
def keys(sqlite_url: str) -> dict[str, str]:
    """One token per role, named after the role."""
    engine = make_engine(sqlite_url)
    with make_sessionmaker(engine)() as session:
        tokens = {role: auth.create_key(session, role, role)[1] for role in auth.ROLES}
    engine.dispose()
    return tokens


@pytest.fixture
def api(sqlite_url: str) -> Iterator[TestClient]:
    """The app with authentication on (explicitly, whatever the environment says), embedded mode."""
    app = create_app(Settings(database_url=sqlite_url, redis_url=None, auth=AuthSettings(disabled=False)))
    with TestClient(app) as client:
        yield client


ROOT = Path(__file__).resolve().parents[2]


@contextlib.contextmanager
def serve_api(workdir: Path, keys: dict[str, str], database_url: str | None = None,
              env: dict[str, str] | None = None) -> Iterator[tuple[str, dict[str, str]]]:
    """uvicorn on a free loopback port over a fresh migrated SQLite database (embedded mode, auth on).

    `keys` maps a key name to its role; yields the base URL and each name's token. `database_url`
    serves another (migrated) database instead, `env` adds BEAMTUNE_ settings.
    """
    if database_url is None:
        url = migrated_sqlite(workdir / "beamtune.db")
    else:
        url = database_url
        migrate.upgrade(url)
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        tokens = {name: auth.create_key(session, name, role)[1] for name, role in keys.items()}
    engine.dispose()
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    settings = dict(env or {})
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    # the 1.5 s database deadline is tested on a cluster of its own (tests/service/test_db_deadline.py); here a
    # shared PostgreSQL on a loaded test machine may take that long to answer
    env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, OMP_NUM_THREADS="1", BEAMTUNE_DB_DEADLINE_S="10")
    env.update(settings)
    log_path = workdir / "server.log"
    with log_path.open("wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.api.app:create_app",
                                 "--host", "127.0.0.1", "--port", str(port), "--log-level", "warning"],
                                cwd=workdir, env=env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(150):
            try:
                if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        else:
            raise RuntimeError(log_path.read_text())
        yield base, tokens
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:  # a server stuck in open streams must not hide the test's own failure
            proc.kill()
            proc.wait()
