"""The RQ worker process: listens on the machine and/or offline queues and runs jobs in-process.

A SimpleWorker runs each job in the worker process itself (no fork per job): the engine
pool and imports are reused, and killing the worker kills its job, which the heartbeat
reaper then reports as failed.

`BeamtuneWorker` also lives through a Redis outage. Redis runs without persistence here, so a
restart forgets every worker, and an RQ worker never registers again: `/health` listed no workers
while ours were alive and working. Ours checks its registration every `REGISTRATION_CHECK_S` (on a
thread of its own, so also while a job runs) and writes it back when Redis has lost it; and the
Redis calls of its work loop that would end the process on a connection error wait for Redis instead.
"""

from __future__ import annotations

import contextlib
import os
import socket
import threading
import time
from collections.abc import Callable
from typing import Any

import redis
from rq import worker_registration
from rq.utils import now, utcformat
from rq.worker import SimpleWorker

from service.db.engine import make_sessionmaker
from service.db.migrate import check_current
from service.locks import redis_client
from service.loops import TickGuard
from service.runs.lifecycle import engine_for, reap_stale_runs
from service.settings import Settings

QUEUE_KINDS = ("machine", "offline")
REGISTRATION_CHECK_S = 1.0


def state_name(state: Any) -> str:
    """RQ's WorkerStatus as its value ("idle", "busy"): str() of the enum gives "WorkerStatus.IDLE"."""
    return str(getattr(state, "value", state))
REDIS_DOWN = (redis.exceptions.ConnectionError, redis.exceptions.TimeoutError)


class BeamtuneWorker(SimpleWorker):
    """A SimpleWorker that registers itself again after Redis lost its keys, and survives Redis outages."""

    # rq doubles its wait for Redis up to this: after an outage, jobs are picked up within seconds, not a minute
    max_connection_wait_time = 2.0

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self._registration_stop = threading.Event()
        self._registration_thread: threading.Thread | None = None

    # -- registration --------------------------------------------------------------------------
    def registered(self) -> bool:
        """Whether Redis lists this worker with its queues (what `Worker.all`, and so `/health`, reads)."""
        with self.connection.pipeline() as pipe:
            pipe.sismember(self.redis_workers_keys, self.key)
            pipe.hexists(self.key, "queues")
            listed, described = pipe.execute()
        return bool(listed) and bool(described)

    def ensure_registered(self) -> bool:
        """Write the worker's keys back if Redis lost them; True if it had to."""
        if self.registered():
            return False
        self.birth_date = self.birth_date or now()
        self.last_heartbeat = now()
        with self.connection.pipeline() as pipe:
            pipe.hset(self.key, mapping={**self.serialize(), "state": state_name(self.get_state())})
            worker_registration.register(self, pipe)
            pipe.expire(self.key, self.worker_ttl + 60)
            pipe.execute()
        self.log.warning("Worker %s: Redis had lost this worker's registration (restarted?): registered again at %s",
                         self.name, utcformat(self.last_heartbeat))
        return True

    def _keep_registered(self) -> None:
        # never let the check end the thread, it is what /health relies on: Redis down is tried again next
        # period (to register again within a period of its return), anything else is logged and backed off
        guard = TickGuard(f"Worker {self.name}: registration check", self.log)
        while not self._registration_stop.wait(guard.delay(REGISTRATION_CHECK_S)):
            guard.run(self._check_registration)

    def _check_registration(self) -> None:
        with contextlib.suppress(*REDIS_DOWN):  # Redis is down: tried again next period
            if not self.ensure_registered():
                # RQ beats only between jobs (a SimpleWorker runs its job in the loop): this thread beats
                # during them too, so `/health` tells a busy worker from a killed one
                self.connection.hset(self.key, "last_heartbeat", utcformat(now()))

    def bootstrap(self, *args: Any, **kwargs: Any) -> None:
        super().bootstrap(*args, **kwargs)
        self._registration_thread = threading.Thread(target=self._keep_registered, name="rq-registration",
                                                     daemon=True)
        self._registration_thread.start()

    def teardown(self) -> None:
        self._registration_stop.set()  # before the death is registered, so nothing registers it again
        if self._registration_thread is not None:
            self._registration_thread.join(timeout=5)
        try:
            super().teardown()
        except REDIS_DOWN as exc:
            self.log.warning("Worker %s: could not register its death, Redis is down: %s", self.name, exc)

    # -- the work loop's Redis calls, which end an RQ worker on a connection error ---------------
    def _wait_for_redis(self, what: str, exc: Exception) -> None:
        self.log.warning("Worker %s: Redis unavailable (%s): %s; waiting for it", self.name, what, exc)
        time.sleep(REGISTRATION_CHECK_S)

    def heartbeat(self, timeout: int | None = None, pipeline: Any = None) -> None:
        if pipeline is not None:
            super().heartbeat(timeout, pipeline)
            return
        try:
            super().heartbeat(timeout)
        except REDIS_DOWN as exc:
            self._wait_for_redis("heartbeat", exc)

    def set_state(self, state: str, pipeline: Any = None) -> None:
        """rq marks the worker idle before its dequeue's own wait for Redis: a Redis that was down there ended
        the process ("could not register its death", exit 0). The state is kept here and written with the
        registration once Redis is back."""
        if pipeline is not None:
            super().set_state(state, pipeline)
            return
        try:
            super().set_state(state)
        except REDIS_DOWN as exc:
            self._state = state
            self._wait_for_redis(f"state {state_name(state)}", exc)

    def check_for_suspension(self, burst: bool) -> None:
        try:
            super().check_for_suspension(burst)
        except REDIS_DOWN as exc:
            self._wait_for_redis("suspension check", exc)

    def run_maintenance_tasks(self) -> None:
        try:
            super().run_maintenance_tasks()
        except REDIS_DOWN as exc:
            self._wait_for_redis("maintenance", exc)

    def execute_job(self, job: Any, queue: Any) -> None:
        """The run's own state is in SQL (the job commits it); what is lost here is RQ's bookkeeping of it."""
        try:
            super().execute_job(job, queue)
        except REDIS_DOWN as exc:
            self._wait_for_redis(f"bookkeeping of job {job.id}", exc)


def run_worker(settings: Settings, queues: list[str], burst: bool = False, name: str | None = None,
               on_ready: Callable[[str, list[str]], None] | None = None) -> None:
    """Work the queues; `on_ready(worker name, queue names)` is called once Redis and the database answered."""
    from rq import Queue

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
    worker = BeamtuneWorker(rq_queues, connection=connection, name=name or f"{socket.gethostname()}:{os.getpid()}")
    if on_ready is not None:
        connection.ping()  # a ready line only once Redis answers
        on_ready(worker.name, [q.name for q in rq_queues])
    worker.work(burst=burst, logging_level="WARNING")
