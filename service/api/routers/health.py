"""GET /health: database, Redis and workers, for operators and load balancers."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from sqlalchemy import text

from service.api.deps import StateDep
from service.db.migrate import current_revision
from service.locks import redis_client

router = APIRouter(tags=["health"])


@router.get("/health")
def health(state: StateDep) -> dict[str, Any]:
    report: dict[str, Any] = {"status": "ok"}
    try:
        with state.engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        revision = current_revision(state.engine)
        report["database"] = {"ok": True, "dialect": state.engine.dialect.name, "revision": revision}
    except Exception as exc:
        report["database"] = {"ok": False, "error": str(exc).splitlines()[0]}
        report["status"] = "degraded"
    url = state.settings.redis_url
    if not url:
        report["redis"] = {"ok": True, "mode": "embedded"}
        report["workers"] = [{"name": "embedded", "queues": ["in-process"], "state": "ready"}]
        return report
    try:
        from rq import Worker

        client = redis_client(url, socket_timeout=2, socket_connect_timeout=2)
        try:
            client.ping()
            queues = {state.settings.machine_queue, state.settings.offline_queue}
            # after a Redis restart, workers register again within seconds (service.worker.BeamtuneWorker)
            workers = [
                {"name": w.name, "queues": w.queue_names(), "state": str(w.get_state())}
                for w in Worker.all(connection=client)
                if queues & set(w.queue_names())
            ]
        finally:
            client.close()
        report["redis"] = {"ok": True, "mode": "rq"}
        report["workers"] = workers
        if not workers:
            report["status"] = "degraded"
    except Exception as exc:
        report["redis"] = {"ok": False, "mode": "rq", "error": str(exc).splitlines()[0]}
        report["workers"] = []
        report["status"] = "degraded"
    return report
