"""Schema migrations (Alembic) and the check that stops a service on a database that is behind."""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine

# Beside the `service` package both in a checkout and in site-packages (the wheel ships `migrations` as a
# package: tests/test_packaging.py installs it and migrates from there).
MIGRATIONS_DIR = Path(__file__).resolve().parents[2] / "migrations"


class DatabaseBehind(RuntimeError):
    """The database schema is older than the code (or empty)."""


def alembic_config(url: str) -> Config:
    config = Config(str(MIGRATIONS_DIR / "alembic.ini"))
    config.set_main_option("script_location", str(MIGRATIONS_DIR))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def upgrade(url: str, revision: str = "head") -> None:
    command.upgrade(alembic_config(url), revision)


def head_revision(url: str) -> str | None:
    return ScriptDirectory.from_config(alembic_config(url)).get_current_head()


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as connection:
        return MigrationContext.configure(connection).get_current_revision()


def check_current(engine: Engine) -> None:
    """Raise `DatabaseBehind` with a one-line message unless the schema is at the code's head."""
    url = engine.url.render_as_string(hide_password=False)
    current, head = current_revision(engine), head_revision(url)
    if current != head:
        where = f"at revision {current}" if current else "not initialised"
        raise DatabaseBehind(
            f"database {engine.url.render_as_string(hide_password=True)} is {where}, the code needs {head}: "
            "run `beamtune db upgrade`"
        )
