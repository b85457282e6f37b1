"""Fixtures for the service tests: real PostgreSQL and SQLite databases, migrated with Alembic.

PostgreSQL runs at 127.0.0.1:5432 (trust auth); each test session creates and drops its own
database so parallel work on the same server does not collide. Redis tests use DB 5 only.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from pathlib import Path

import psycopg
import pytest
import sqlalchemy as sa
from sqlalchemy import Engine, text
from sqlalchemy.exc import OperationalError

from service.db import migrate
from service.db.engine import make_engine
from tests.databases import migrated_sqlite

PG_ADMIN = os.environ.get("BEAMTUNE_TEST_PG", "postgresql://postgres@127.0.0.1:5432/test")
PG_DB = f"beamtune_test_service_{os.getpid()}"  # own database per test session
REDIS_URL = os.environ.get("BEAMTUNE_TEST_REDIS", "redis://127.0.0.1:6379/5")


def _pg_url(db: str) -> str:
    base = PG_ADMIN.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg://")
    return f"{base}/{db}"


@pytest.fixture(scope="session")
def pg_url() -> Iterator[str]:
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {PG_DB} WITH (FORCE)")
        conn.execute(f"CREATE DATABASE {PG_DB}")
    url = _pg_url(PG_DB)
    migrate.upgrade(url)
    yield url
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {PG_DB} WITH (FORCE)")


def _truncate(engine: Engine) -> None:
    """Empty every table. An embedded job or sampler of the previous test may still be committing its last
    row: PostgreSQL then picks the TRUNCATE as a deadlock's victim, and it is tried again."""
    tables = ["audit_events", "transitions", "episodes", "runs", "policies", "datasets", "schedules", "machines",
              "machine_leases", "machine_states", "api_keys"]
    for attempt in range(5):
        try:
            with engine.begin() as conn:
                if engine.dialect.name == "postgresql":
                    conn.execute(text(f"TRUNCATE {', '.join(tables)} RESTART IDENTITY CASCADE"))
                else:
                    for table in tables:
                        conn.execute(text(f"DELETE FROM {table}"))
            return
        except OperationalError as exc:
            if "deadlock detected" not in str(exc) or attempt == 4:
                raise
            time.sleep(0.2)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """A migrated, empty database on each backend."""
    if request.param == "sqlite":
        url = migrated_sqlite(tmp_path / 'beamtune.db')
        yield url
        return
    url = request.getfixturevalue("pg_url")
    engine = make_engine(url)
    _truncate(engine)
    engine.dispose()
    yield url


@pytest.fixture
def pg_clean(pg_url: str) -> str:
    engine = make_engine(pg_url)
    _truncate(engine)
    engine.dispose()
    return pg_url


@pytest.fixture(scope="package", autouse=True)
def _auth_off_for_service_tests() -> Iterator[None]:
    """These tests are about jobs and storage, not keys: run them with the explicit auth-off setting
    (tests/ux/test_auth.py covers keys and roles). Package scope so the module-scoped stacks see it too."""
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BEAMTUNE_AUTH_DISABLED", "1")
        yield


@pytest.fixture(params=["sqlite", "postgresql"])
def database_at_0006(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[str]:
    """An empty database for a migration test to take to revision 0006 and on (its own, on PostgreSQL)."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path / 'old.db'}"
        return
    name = f"beamtune_migrate_{os.getpid()}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        conn.execute(f"CREATE DATABASE {name}")
    yield _pg_url(name)
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def runs_at_0007() -> sa.TableClause:
    """The runs table's columns a migration test writes before revision 0008 (no ORM model: it has changed since)."""
    return sa.table("runs", sa.column("id", sa.Integer), sa.column("kind", sa.String),
                    sa.column("machine", sa.String), sa.column("algorithm", sa.String),
                    sa.column("status", sa.String), sa.column("options", sa.JSON), sa.column("budget", sa.Integer),
                    sa.column("params", sa.JSON), sa.column("progress", sa.JSON), sa.column("metrics", sa.JSON),
                    sa.column("attempts", sa.Integer), sa.column("cancel_requested", sa.Boolean),
                    sa.column("created_at", sa.DateTime(timezone=True)))
