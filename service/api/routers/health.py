"""GET /health: database, Redis and workers, for operators and load balancers.

It answers within the database deadline whatever the database does: while the watch says the database is
silent (service.db.deadline) it is reported down without a read; otherwise its check and Redis's run in
threads of their own (never queued behind requests stuck on the database), the database's waited for at
most DATABASE_WAIT_S."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fastapi import APIRouter
from sqlalchemy import text

from service.api.deps import AppState, StateDep
from service.db.migrate import current_revision
from service.locks import redis_client

router = APIRouter(tags=["health"])
CHECKS = ThreadPoolExecutor(max_workers=4, thread_name_prefix="health")  # its own threads, see above
DATABASE_WAIT_S = 1.0  # at most the deadline: a load balancer's probe gets its answer well within 2 s
REDIS_WAIT_S = 3.0  # Redis's own socket timeouts are 2 s


@router.get("/health")
async def health(state: StateDep) -> dict[str, Any]:
    report: dict[str, Any] = {"status": "ok"}
    loop = asyncio.get_running_loop()
    url = state.settings.redis_url
    redis_check = loop.run_in_executor(CHECKS, _redis, state) if url else None
    down = state.database_down()
    if down is not None:
        report["database"] = {"ok": False, "state": "down", "error": down}
    else:
        wait_s = min(DATABASE_WAIT_S, state.db_watch.deadline_s) if state.db_watch is not None else None
        try:
            report["database"] = await asyncio.wait_for(loop.run_in_executor(CHECKS, _database, state), wait_s)
        except TimeoutError:
            report["database"] = {"ok": False, "state": "down",
                                  "error": f"the database did not answer within {wait_s:g} s"}
        except Exception as exc:
            report["database"] = {"ok": False, "error": (str(exc).splitlines() or [type(exc).__name__])[0]}
    if not report["database"]["ok"]:
        report["status"] = "degraded"
    if redis_check is None:
        report["redis"] = {"ok": True, "mode": "embedded"}
        report["workers"] = [{"name": "embedded", "queues": ["in-process"], "state": "ready"}]
        return report
    try:
        workers = await asyncio.wait_for(redis_check, REDIS_WAIT_S)
        report["redis"] = {"ok": True, "mode": "rq"}
        report["workers"] = workers
        if not workers:
            report["status"] = "degraded"
    except Exception as exc:
        error = "Redis did not answer in time" if isinstance(exc, TimeoutError) else str(exc).splitlines()[0]
        report["redis"] = {"ok": False, "mode": "rq", "error": error}
        report["workers"] = []
        report["status"] = "degraded"
    return report


def _database(state: AppState) -> dict[str, Any]:
    with state.engine.connect() as connection:
        connection.execute(text("SELECT 1"))
    revision = current_revision(state.engine)
    return {"ok": True, "dialect": state.engine.dialect.name, "revision": revision}


def _redis(state: AppState) -> list[dict[str, Any]]:
    from rq import Worker

    assert state.settings.redis_url is not None
    client = redis_client(state.settings.redis_url, socket_timeout=2, socket_connect_timeout=2)
    try:
        client.ping()
        queues = {state.settings.machine_queue, state.settings.offline_queue}
        # after a Redis restart, workers register again within seconds (service.worker.BeamtuneWorker)
        return [
            {"name": w.name, "queues": w.queue_names(), "state": str(w.get_state())}
            for w in Worker.all(connection=client)
            if queues & set(w.queue_names())
        ]
    finally:
        client.close()
