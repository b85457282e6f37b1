"""GET /health: database, Redis, workers, the machines' lines, this API's reaper, the scheduler (from its
heartbeat in Redis) and the schedules it skips, for operators and load balancers. "degraded" when any of
them needs an operator: a part that does not answer, no live worker, a machine with runs in line and no
progress for longer than a lock lease (service.runs.line.stalled_machines), enabled schedules with no
live scheduler, or one whose ticks fail (schedules that silently never fire).

It answers within the database deadline whatever the database does: while the watch says the database is
silent (service.db.deadline) it is reported down without a read; otherwise its checks and Redis's run in
threads of their own (never queued behind requests stuck on the database), the database's waited for at
most DATABASE_WAIT_S."""

from __future__ import annotations

import asyncio
import datetime as dt
from concurrent.futures import ThreadPoolExecutor
from typing import Any

from fastapi import APIRouter
from sqlalchemy import select, text

from service.api.deps import AppState, StateDep
from service.db.migrate import current_revision
from service.db.models import Schedule, utcnow
from service.locks import redis_client
from service.runs.line import stalled_machines
from service.scheduler import heartbeat_key, schedule_problems, scheduler_status
from service.worker import state_name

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
    enabled = 0
    down = state.database_down()
    if down is not None:
        report["database"] = {"ok": False, "state": "down", "error": down}
    else:
        wait_s = min(DATABASE_WAIT_S, state.db_watch.deadline_s) if state.db_watch is not None else None
        try:
            database, stalled, enabled, skipped = await asyncio.wait_for(
                loop.run_in_executor(CHECKS, _database, state), wait_s)
            report.update(database=database, stalled=stalled, schedules={"enabled": enabled, "skipped": skipped})
            if stalled or skipped:
                report["status"] = "degraded"
        except TimeoutError:
            report["database"] = {"ok": False, "state": "down",
                                  "error": f"the database did not answer within {wait_s:g} s"}
        except Exception as exc:
            report["database"] = {"ok": False, "error": (str(exc).splitlines() or [type(exc).__name__])[0]}
    if not report["database"]["ok"]:
        report["status"] = "degraded"
    if state.reaper is not None:
        report["reaper"] = {"ok": state.reaper.failures == 0, "failures": state.reaper.failures,
                            "last_error": state.reaper.last_error}
        if state.reaper.failures:
            report["status"] = "degraded"
    if redis_check is None:
        report["redis"] = {"ok": True, "mode": "embedded"}
        report["workers"] = [{"name": "embedded", "queues": ["in-process"], "state": "ready"}]
        report["scheduler"] = {"alive": None, "why": "a scheduler's heartbeat needs Redis (BEAMTUNE_REDIS_URL)"}
        return report
    try:
        scheduler, workers, lost = await asyncio.wait_for(redis_check, REDIS_WAIT_S)
        report.update(redis={"ok": True, "mode": "rq"}, scheduler=scheduler, workers=workers, lost_workers=lost)
        if enabled and (not scheduler["alive"] or scheduler.get("failures")):
            report["status"] = "degraded"  # schedules that no scheduler fires
        if not workers:
            report["status"] = "degraded"
    except Exception as exc:
        error = "Redis did not answer in time" if isinstance(exc, TimeoutError) else str(exc).splitlines()[0]
        report["redis"] = {"ok": False, "mode": "rq", "error": error}
        report["workers"], report["lost_workers"] = [], []
        report["status"] = "degraded"
    return report


def _database(state: AppState) -> tuple[dict[str, Any], list[dict[str, Any]], int, list[dict[str, Any]]]:
    """The database's answer, the machines whose line stalls, and the enabled and skipped schedules."""
    with state.engine.connect() as connection:
        connection.execute(text("SELECT 1"))
    revision = current_revision(state.engine)
    database = {"ok": True, "dialect": state.engine.dialect.name, "revision": revision}
    with state.sessions() as session:
        stalls = stalled_machines(session, state.settings.lock_lease_s)
        schedules = session.scalars(select(Schedule).where(Schedule.enabled.is_(True)).order_by(Schedule.id)).all()
    stalled = [
        {"machine": s.machine, "queued": s.queued, "since": s.since.isoformat(), "holder": s.holder,
         "detail": f"{s.queued} run(s) in line and no progress for {s.seconds:.0f} s"
                   + (f" (run {s.holder} holds the machine)" if s.holder is not None else "")}
        for s in stalls]
    problems = schedule_problems(state.settings, schedules)
    skipped = [{"id": s.id, "name": s.name, "machine": s.machine, "problem": problems[s.id]}
               for s in schedules if s.id in problems]
    return database, stalled, len(schedules), skipped


def _redis(state: AppState) -> tuple[dict[str, Any], list[dict[str, Any]], list[dict[str, Any]]]:
    """The scheduler's heartbeat, the live workers and the lost ones (no beat for a staleness period)."""
    from rq import Worker

    assert state.settings.redis_url is not None
    client = redis_client(state.settings.redis_url, socket_timeout=2, socket_connect_timeout=2)
    try:
        client.ping()
        scheduler = scheduler_status(client.get(heartbeat_key(state.settings.queue_prefix)))
        queues = {state.settings.machine_queue, state.settings.offline_queue}
        # after a Redis restart, workers register again within seconds (service.worker.BeamtuneWorker); a
        # worker beats every second, busy or not: one silent for longer than a run's staleness limit was
        # killed, and is listed apart, not as busy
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
        return scheduler, workers, lost
    finally:
        client.close()
