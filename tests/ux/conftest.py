"""Fixtures for the control-room tests: a migrated SQLite database and keys of each role."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service import auth
from service.api.app import create_app
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.settings import AuthSettings, Settings


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    url = f"sqlite:///{tmp_path / 'beamtune.db'}"
    migrate.upgrade(url)
    return url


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
