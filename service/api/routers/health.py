"""GET /health: database, Redis, workers, the machines' lines, this API's reaper, the scheduler (from its
heartbeat in Redis) and the schedules it skips, for operators and load balancers. "degraded" when any of
them needs an operator: a part that does not answer, no live worker, a machine with runs in line and no
progress for longer than a lock lease (service.runs.line.stalled_machines), enabled schedules with no
live scheduler, or one whose ticks fail (schedules that silently never fire)."""

from __future__ import annotations

import datetime as dt
from typing import Any

from fastapi import APIRouter
from sqlalchemy import select, text

from service.api.deps import AppState, StateDep
from service.db.engine import make_sessionmaker
from service.db.migrate import current_revision
from service.db.models import Schedule, utcnow
from service.locks import redis_client
from service.runs.line import stalled_machines
from service.scheduler import heartbeat_key, schedule_problems, scheduler_status
from service.worker import state_name

router = APIRouter(tags=["health"])


@router.get("/health")
def health(state: StateDep) -> dict[str, Any]:
    report: dict[str, Any] = {"status": "ok"}
    try:
        with state.engine.connect() as connection:
            connection.execute(text("SELECT 1"))
        revision = current_revision(state.engine)
        report["database"] = {"ok": True, "dialect": state.engine.dialect.name, "revision": revision}
        with make_sessionmaker(state.engine)() as session:
            stalls = stalled_machines(session, state.settings.lock_lease_s)
        report["stalled"] = [
            {"machine": s.machine, "queued": s.queued, "since": s.since.isoformat(), "holder": s.holder,
             "detail": f"{s.queued} run(s) in line and no progress for {s.seconds:.0f} s"
                       + (f" (run {s.holder} holds the machine)" if s.holder is not None else "")}
            for s in stalls]
        enabled, skipped = _schedules(state)
        report["schedules"] = {"enabled": enabled, "skipped": skipped}
        if stalls or skipped:
            report["status"] = "degraded"
    except Exception as exc:
        report["database"] = {"ok": False, "error": str(exc).splitlines()[0]}
        report["status"] = "degraded"
        enabled = 0
    if state.reaper is not None:
        report["reaper"] = {"ok": state.reaper.failures == 0, "failures": state.reaper.failures,
                            "last_error": state.reaper.last_error}
        if state.reaper.failures:
            report["status"] = "degraded"
    url = state.settings.redis_url
    if not url:
        report["redis"] = {"ok": True, "mode": "embedded"}
        report["workers"] = [{"name": "embedded", "queues": ["in-process"], "state": "ready"}]
        report["scheduler"] = {"alive": None, "why": "a scheduler's heartbeat needs Redis (BEAMTUNE_REDIS_URL)"}
        return report
    try:
        from rq import Worker

        client = redis_client(url, socket_timeout=2, socket_connect_timeout=2)
        try:
            client.ping()
            report["scheduler"] = scheduler_status(client.get(heartbeat_key(state.settings.queue_prefix)))
            if enabled and (not report["scheduler"]["alive"] or report["scheduler"].get("failures")):
                report["status"] = "degraded"  # schedules that no scheduler fires
            queues = {state.settings.machine_queue, state.settings.offline_queue}
            # after a Redis restart, workers register again within seconds (service.worker.BeamtuneWorker)
            # a worker beats every second, busy or not (service.worker); one silent for longer than a run's
            # staleness limit was killed: it is listed apart, not as busy
            now, lost_after = utcnow(), dt.timedelta(seconds=state.settings.stale_after_s)
            workers, lost = [], []
            for w in Worker.all(connection=client):
                if not queues & set(w.queue_names()):
                    continue
                entry = {"name": w.name, "queues": w.queue_names(), "state": state_name(w.get_state())}
                beat = None if w.last_heartbeat is None else w.last_heartbeat.replace(tzinfo=dt.UTC)
                if beat is not None and now - beat > lost_after:
                    lost.append({**entry, "state": f"lost: no heartbeat since {beat.isoformat()}"})
                else:
                    workers.append(entry)
        finally:
            client.close()
        report["redis"] = {"ok": True, "mode": "rq"}
        report["workers"] = workers
        report["lost_workers"] = lost
        if not workers:
            report["status"] = "degraded"
    except Exception as exc:
        report["redis"] = {"ok": False, "mode": "rq", "error": str(exc).splitlines()[0]}
        report["workers"], report["lost_workers"] = [], []
        report["status"] = "degraded"
    return report


def _schedules(state: AppState) -> tuple[int, list[dict[str, Any]]]:
    """How many schedules are enabled, and those of them the scheduler skips, with why."""
    with state.sessions() as session:
        enabled = session.scalars(select(Schedule).where(Schedule.enabled.is_(True)).order_by(Schedule.id)).all()
    problems = schedule_problems(state.settings, enabled)
    return len(enabled), [{"id": s.id, "name": s.name, "machine": s.machine, "problem": problems[s.id]}
                          for s in enabled if s.id in problems]
