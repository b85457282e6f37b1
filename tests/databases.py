"""Fresh SQLite databases at the head revision, copied from one migrated per test process.

Migrating takes ~0.3-1 s of Alembic per database; a copy of a migrated file takes milliseconds,
and it is the same schema (tests/service/test_store.py migrates step by step for the migrations
themselves)."""

from __future__ import annotations

import atexit
import shutil
import sqlite3
import tempfile
from pathlib import Path

from service.db import migrate

_template: Path | None = None


def _migrated_template() -> Path:
    global _template
    if _template is None:
        folder = Path(tempfile.mkdtemp(prefix="beamtune-template-"))
        atexit.register(shutil.rmtree, folder, True)
        path = folder / "head.db"
        migrate.upgrade(f"sqlite:///{path}")
        _template = path
    return _template


def migrated_sqlite(path: Path) -> str:
    """A SQLite database at `path`, at the code's head revision; returns its URL."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with sqlite3.connect(_migrated_template()) as source, sqlite3.connect(path) as target:
        source.backup(target)  # a consistent copy, whatever the journal mode
    return f"sqlite:///{path}"
