"""Engines and sessions, with the per-backend settings that matter for many small commits."""

from __future__ import annotations

import math
from typing import Any

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.orm import Session, sessionmaker

from service.db.deadline import install_refusals
from service.settings import get_settings


def make_engine(url: str, *, statement_timeout_s: float | None = None, **kwargs: Any) -> Engine:
    """An engine for `url`; SQLite gets WAL and a busy timeout so the API can read while a job writes.

    PostgreSQL gets the deadlines of the settings (BEAMTUNE_DB_*): a connect timeout (a server that
    accepts TCP but never answers the handshake), a pool timeout (no connection free), a statement
    timeout (`statement_timeout_s` overrides it; 0: none, as migrations need), TCP keepalives and a TCP
    user timeout (a host gone from the network). None of these fires while the server's processes are
    stopped: a request's deadline for that is client-side (service.db.deadline)."""
    if url.startswith("sqlite"):
        engine = create_engine(url, connect_args={"check_same_thread": False, "timeout": 30}, **kwargs)

        @event.listens_for(engine, "connect")
        def _sqlite_pragmas(dbapi_connection: Any, _record: Any) -> None:
            cursor = dbapi_connection.cursor()
            cursor.execute("PRAGMA journal_mode=WAL")
            cursor.execute("PRAGMA synchronous=NORMAL")
            cursor.execute("PRAGMA foreign_keys=ON")
            cursor.close()

        return engine
    settings = get_settings()
    kwargs.setdefault("pool_pre_ping", True)
    # The API serves up to 40 requests at once (anyio's thread pool); don't make them queue for connections.
    kwargs.setdefault("pool_size", 20)
    kwargs.setdefault("max_overflow", 30)
    kwargs.setdefault("pool_timeout", settings.db_pool_timeout_s)
    if url.startswith("postgresql"):
        statement_s = settings.db_statement_timeout_s if statement_timeout_s is None else statement_timeout_s
        connect_args = {
            "connect_timeout": max(2, math.ceil(settings.db_connect_timeout_s)),  # libpq: whole seconds, 2 at least
            "keepalives": 1, "keepalives_idle": 10, "keepalives_interval": 5, "keepalives_count": 3,
            "tcp_user_timeout": 30_000,  # ms that sent data may stay unacknowledged before the connection drops
            **({"options": f"-c statement_timeout={round(statement_s * 1000)}"} if statement_s > 0 else {}),
        }
        kwargs["connect_args"] = {**connect_args, **kwargs.get("connect_args", {})}
    engine = create_engine(url, **kwargs)
    install_refusals(engine)
    return engine


def make_sessionmaker(engine: Engine) -> sessionmaker[Session]:
    return sessionmaker(engine, expire_on_commit=False)
