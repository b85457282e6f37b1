"""The RQ worker process: listens on the machine and/or offline queues and runs jobs in-process.

A SimpleWorker runs each job in the worker process itself (no fork per job): the engine
pool and imports are reused, and killing the worker kills its job, which the heartbeat
reaper then reports as failed.
"""

from __future__ import annotations

import os
import socket

from service.db.engine import make_sessionmaker
from service.db.migrate import check_current
from service.jobs import engine_for, reap_stale_runs
from service.locks import redis_client
from service.settings import Settings

QUEUE_KINDS = ("machine", "offline")


def run_worker(settings: Settings, queues: list[str], burst: bool = False, name: str | None = None) -> None:
    from rq import Queue
    from rq.worker import SimpleWorker

    if settings.redis_url is None:
        raise ValueError("BEAMTUNE_REDIS_URL is not set: workers need Redis (without it, `beamtune serve` runs jobs)")
    unknown = [q for q in queues if q not in QUEUE_KINDS]
    if unknown or not queues:
        raise ValueError(f"unknown queue(s) {', '.join(unknown) or '(none)'}; use machine and/or offline")
    engine = engine_for(settings.database_url)
    check_current(engine)
    # A worker that starts after a crash reports the runs its predecessor left behind (the API and the
    # scheduler reap continuously; this covers a deployment that runs neither right now).
    reap_stale_runs(make_sessionmaker(engine), settings.stale_after_s)
    names = {"machine": settings.machine_queue, "offline": settings.offline_queue}
    connection = redis_client(settings.redis_url)
    rq_queues = [Queue(names[q], connection=connection) for q in queues]
    worker = SimpleWorker(rq_queues, connection=connection, name=name or f"{socket.gethostname()}:{os.getpid()}")
    worker.work(burst=burst, logging_level="WARNING")
