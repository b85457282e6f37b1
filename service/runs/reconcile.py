"""The reconciler: nothing stays queued that no worker will run.

A run's ticket can be lost: an API that died between the commit and the enqueue, a Redis restart
without persistence, a hand-on that found the queue down. For each free machine whose line has a
run a worker may take, that run gets a ticket unless one is pending; an offline run without a
pending ticket gets one too. A run whose ticket failed before it could be claimed is failed with
the queue's reason. And `make_dispatcher` picks the dispatch a service's settings ask for.
"""

from __future__ import annotations

import datetime as dt

from sqlalchemy import select, update
from sqlalchemy.orm import Session, sessionmaker

from service.db.models import Run, RunStatus, utcnow
from service.runs.dispatch import Dispatcher, RQDispatcher
from service.runs.line import first_in_line, run_by, uses_machine
from service.settings import Settings


def reconcile_queued(sessions: sessionmaker[Session], dispatcher: Dispatcher, older_than_s: float = 5.0,
                     now: dt.datetime | None = None) -> dict[str, list[int]]:
    """Tickets for the runs that lost theirs (module docstring); what was requeued and what failed."""
    now = now or utcnow()
    cutoff = now - dt.timedelta(seconds=older_than_s)
    report: dict[str, list[int]] = {"requeued": [], "failed": []}
    with sessions() as session:
        stranded = session.scalars(
            select(Run).where(Run.status == RunStatus.QUEUED, Run.queued_at < cutoff).order_by(Run.id)
        ).all()
        lines_seen: set[str] = set()
        for run in stranded:
            if run_by(run) is not None:
                continue  # its own process claims it (the reaper fails it if that process stops)
            state = dispatcher.job_state(run)
            if state is not None and state.startswith("failed"):
                session.execute(update(Run).where(Run.id == run.id, Run.status == RunStatus.QUEUED).values(
                    status=RunStatus.FAILED, finished_at=now, error=f"the worker could not start the job ({state})"))
                report["failed"].append(run.id)
            elif not uses_machine(run):
                if state is None:
                    dispatcher.enqueue(run)
                    report["requeued"].append(run.id)
            elif run.machine not in lines_seen:
                lines_seen.add(run.machine)
                turn = first_in_line(session, run.machine)  # a machine that is held hands on at its run's end
                if turn is not None and dispatcher.job_state(turn) is None:
                    dispatcher.enqueue(turn)
                    report["requeued"].append(turn.id)
        session.commit()
    return report


def make_dispatcher(settings: Settings) -> Dispatcher:
    """RQ when Redis is configured, else the embedded threads."""
    from service.runs.embedded import EmbeddedDispatcher

    if settings.redis_url:
        return RQDispatcher(settings)
    return EmbeddedDispatcher(settings)
