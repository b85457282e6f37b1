"""Database deadlines: every route answers, and says why, while the database's processes are stopped.

Before: with PostgreSQL's processes stopped (SIGSTOP) the kernel still accepts connections and data, so
no timeout fired and /health, /metrics and every route hung (no answer within 20 s). Now the API's
client-side deadline (service.db.deadline) answers 503 with the reason, /health says the database is
down, a request answered 503 writes nothing when the server wakes, and the service is back by itself.
The slow test stops a private PostgreSQL cluster of its own (benchmarks.db_outage.PrivatePostgres);
the 2 s target is measured by `python -m benchmarks.db_outage`, not asserted on a shared machine.
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
from sqlalchemy import create_engine, text

from benchmarks.db_outage import ROUTES, PrivatePostgres, Served, ask_all
from service.api.app import create_app
from service.db.deadline import CURRENT, DatabaseDeadline, DatabaseNotAnswering, Ticket, install_refusals
from service.db.engine import make_engine
from service.settings import Settings
from tests.service.conftest import migrated_sqlite


class Watch:
    """A stand-in for DatabaseWatch: down once told so."""

    def __init__(self) -> None:
        self.reason: str | None = None

    def down_reason(self) -> str | None:
        return self.reason


def _call(watch: Watch, go_down_after_s: float, release_after_s: float,
          start_first: bool = False) -> tuple[list[dict[str, Any]], list[Ticket | None], float]:
    """Drive DatabaseDeadline around `app` once: the messages it sent, the tickets the app saw, and when the
    first answer went out (seconds after the call)."""
    sent: list[dict[str, Any]] = []
    seen: list[Ticket | None] = []
    first: list[float] = []

    async def main() -> None:
        release = asyncio.Event()

        async def inner(scope: Any, receive: Any, send: Any) -> None:
            seen.append(CURRENT.get())
            if start_first:
                await send({"type": "http.response.start", "status": 200, "headers": []})
            await release.wait()  # a thread stuck on the database, as the event loop sees it
            if not start_first:
                await send({"type": "http.response.start", "status": 200, "headers": []})
            await send({"type": "http.response.body", "body": b"late"})

        async def receive() -> Any:
            return {"type": "http.request", "body": b""}

        async def send(message: Any) -> None:
            if not first:
                first.append(time.monotonic() - t0)
            sent.append(message)

        loop = asyncio.get_running_loop()
        loop.call_later(go_down_after_s, lambda: setattr(watch, "reason", "the database did not answer within 1.5 s"))
        loop.call_later(release_after_s, release.set)
        t0 = time.monotonic()
        await DatabaseDeadline(inner, watch, first_check_s=0.05, tick_s=0.05)(  # type: ignore[arg-type]
            {"type": "http", "method": "GET", "path": "/x", "headers": []}, receive, send)

    asyncio.run(main())
    return sent, seen, first[0] if first else float("nan")


def test_an_unanswered_request_gets_a_503_once_the_database_is_silent() -> None:
    sent, seen, first_s = _call(Watch(), go_down_after_s=0.3, release_after_s=1.5)
    starts = [m for m in sent if m["type"] == "http.response.start"]
    assert [m["status"] for m in starts] == [503], sent  # the app's late 200 was dropped
    body = b"".join(m.get("body", b"") for m in sent)
    assert b"the database did not answer within 1.5 s" in body and b"late" not in body, body
    assert first_s < 1.2, first_s  # answered at the watch's word, not when the app finished (1.5 s)
    assert seen[0] is not None and seen[0].abandoned  # the app's later statements are refused


def test_a_request_is_not_cut_while_the_database_answers_nor_once_its_answer_started() -> None:
    sent, seen, _ = _call(Watch(), go_down_after_s=10, release_after_s=0.4)
    assert [m.get("status") for m in sent if m["type"] == "http.response.start"] == [200]
    assert seen[0] is not None and not seen[0].abandoned
    sent, seen, _ = _call(Watch(), go_down_after_s=0.1, release_after_s=0.5, start_first=True)
    assert [m.get("status") for m in sent if m["type"] == "http.response.start"] == [200]
    assert b"late" in b"".join(m.get("body", b"") for m in sent)  # an event stream is never cut


def test_an_abandoned_requests_statements_and_commits_are_refused(tmp_path: Path) -> None:
    engine = create_engine(f"sqlite:///{tmp_path / 'x.db'}")
    install_refusals(engine)
    with engine.begin() as connection:
        connection.execute(text("CREATE TABLE t (x INTEGER)"))
    ticket = Ticket()
    token = CURRENT.set(ticket)
    try:
        with engine.connect() as connection:
            connection.execute(text("INSERT INTO t VALUES (1)"))
            ticket.abandoned = True  # answered 503 while this statement waited
            with pytest.raises(DatabaseNotAnswering, match="answered 503"):
                connection.commit()
            connection.rollback()
            with pytest.raises(DatabaseNotAnswering):
                connection.execute(text("INSERT INTO t VALUES (2)"))
    finally:
        CURRENT.reset(token)
    with engine.connect() as connection:
        assert connection.execute(text("SELECT count(*) FROM t")).scalar() == 0  # nothing written behind its back
    engine.dispose()


def test_postgresql_engines_carry_the_deadlines(pg_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    engine = make_engine(pg_url)
    with engine.connect() as connection:
        assert connection.exec_driver_sql("SHOW statement_timeout").scalar() == "1min"
        parameters = connection.connection.dbapi_connection.info.get_parameters()  # type: ignore[union-attr]
        assert parameters["connect_timeout"] == "2" and parameters["keepalives"] == "1", parameters
    assert engine.pool.timeout() == 5.0  # type: ignore[attr-defined]
    engine.dispose()
    monkeypatch.setenv("BEAMTUNE_DB_STATEMENT_TIMEOUT_S", "0")
    monkeypatch.setenv("BEAMTUNE_DB_POOL_TIMEOUT_S", "3")
    engine = make_engine(pg_url)
    with engine.connect() as connection:
        assert connection.exec_driver_sql("SHOW statement_timeout").scalar() == "0"
    assert engine.pool.timeout() == 3.0  # type: ignore[attr-defined]
    engine.dispose()
    engine = make_engine(pg_url, statement_timeout_s=2.5)  # what a caller asks for wins
    with engine.connect() as connection:
        assert connection.exec_driver_sql("SHOW statement_timeout").scalar() == "2500ms"
    engine.dispose()


def test_sqlite_is_not_watched(tmp_path: Path) -> None:
    """SQLite is a file of this host: no watch, no deadline middleware, no connect options."""
    app = create_app(Settings(database_url=migrated_sqlite(tmp_path / "b.db"), redis_url=None))
    assert app.state.beamtune.db_watch is None
    assert not any(m.cls is DatabaseDeadline for m in app.user_middleware)


@pytest.mark.slow
def test_every_route_answers_while_the_databases_processes_are_stopped() -> None:
    """Needs PostgreSQL's server binaries (initdb, pg_ctl), as the suite's PostgreSQL does."""
    pg = PrivatePostgres().start()
    served: Served | None = None
    try:
        served = Served(pg.url)
        assert all(r["status"] in (200, 201) for r in ask_all(served, 30)), "warm-up"
        pg.stop_processes()
        for phase in ("right after the stop", "3 s into it"):
            answers = {r["route"]: r for r in ask_all(served, 15)}  # generous: the machine is shared
            assert all(r["status"] is not None for r in answers.values()), (phase, answers)
            health = answers["GET /health"]
            assert health["status"] == 200 and '"ok": false' in health["said"], (phase, health)
            assert '"status": "degraded"' in health["said"] and '"state": "down"' in health["said"], (phase, health)
            metrics = answers["GET /metrics"]
            assert (metrics["status"] == 200 and metrics["said"].endswith(" 0.0")) or (
                metrics["status"] == 503 and "database" in metrics["said"]), (phase, metrics)
            for route in ("GET /api/v1/runs", "POST /api/v1/datasets"):
                assert answers[route]["status"] == 503, (phase, answers[route])
                assert "the database did not answer within" in answers[route]["said"], (phase, answers[route])
            if phase == "right after the stop":
                time.sleep(3)
        pg.continue_processes()
        deadline = time.monotonic() + 30
        while httpx.get(f"{served.base}/health", timeout=15).json()["status"] != "ok":
            assert time.monotonic() < deadline, "/health not ok within 30 s of SIGCONT"
            time.sleep(0.1)
        after = {r["route"]: r for r in ask_all(served, 30)}
        assert [after[route]["status"] for route in ROUTES] == [200, 200, 200, 201], after
        names = [d["name"] for d in httpx.get(f"{served.base}/api/v1/datasets", timeout=30,
                                              headers={"X-API-Key": served.key}).json()]
        assert sorted(names) == [served.upload_name(1), served.upload_name(4)], names  # no 503'd upload was written
    finally:
        if served is not None:
            served.close()
        pg.close()
