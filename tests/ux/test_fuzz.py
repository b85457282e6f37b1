"""Schemathesis fuzzes the OpenAPI schema against a running uvicorn server with an admin key:
no 500s, every response conforms to the documented schema and content type.

Bounded (a few examples per operation) so it fits the suite; embedded mode on SQLite. Random
strings almost never name a real machine, so the fuzzer does not start machine jobs.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.checks import content_type_conformance, not_a_server_error, response_schema_conformance

from service import auth
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = int(os.environ.get("BEAMTUNE_FUZZ_EXAMPLES", "8"))


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[str, str]]:
    tmp = tmp_path_factory.mktemp("fuzz")
    url = f"sqlite:///{tmp / 'beamtune.db'}"
    migrate.upgrade(url)
    with make_sessionmaker(make_engine(url))() as session:
        token = auth.create_key(session, "fuzzer-7f3a9c", "admin")[1]
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, OMP_NUM_THREADS="1")
    log = (tmp / "server.log").open("wb")
    proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory", "service.api.app:create_app", "--host",
                             "127.0.0.1", "--port", str(port), "--log-level", "warning"], cwd=tmp, env=env,
                            stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        for _ in range(150):
            try:
                if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.2)
        yield base, token
    finally:
        proc.terminate()
        proc.wait(10)


def _openapi() -> dict:
    """The served schema, from the app itself (collection time; the calls go to the live server)."""
    from service.api.app import create_app
    from service.settings import Settings

    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{tmp}/schema.db"
        migrate.upgrade(url)
        document: dict = create_app(Settings(database_url=url)).openapi()
    return document


schema = schemathesis.openapi.from_dict(_openapi())


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, suppress_health_check=list(HealthCheck), derandomize=True)
def test_api_fuzz(case: schemathesis.Case, live: tuple[str, str]) -> None:
    base, token = live
    if case.path.endswith("/events"):
        case.query = {**(case.query or {}), "interval": 0.1}
    case.call_and_validate(base_url=base, headers={"X-API-Key": token}, timeout=30,
                           checks=[not_a_server_error, response_schema_conformance, content_type_conformance])
