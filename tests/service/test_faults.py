"""One writer per machine whatever fails, on the service as deployed: a real uvicorn API, real `rq`
worker processes, PostgreSQL, and Redis (the shared one, or a Redis server of the test's own that
it kills and restarts). These are the cases of the one-writer issue, reproduced as a hostile
tester did: a paused worker, a Redis that dies under a training, a queue that is down when a run
is created, and a run that was committed but never enqueued."""

from __future__ import annotations

import datetime as dt
import itertools
import os
import signal
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import redis
from sqlalchemy import select

from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Policy, Run
from service.fencing import current_holder
from tests.control_systems import free_port
from tests.service.conftest import _truncate
from tests.service.test_workers import Stack

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out


def _clean(pg_url: str) -> None:
    engine = make_engine(pg_url)
    _truncate(engine)
    engine.dispose()


def _pid(run: dict[str, object]) -> int:
    return int(str(run["worker"]).split(":")[1])  # host:pid:thread


def _audit_order(stack: Stack, run_ids: list[int]) -> list[int]:
    with make_sessionmaker(make_engine(stack.settings.database_url))() as s:
        return list(s.scalars(
            select(AuditEvent.run_id).where(AuditEvent.run_id.in_(run_ids)).order_by(AuditEvent.id)
        ).all())


def _policy_kinds(stack: Stack, run_id: int) -> list[str]:
    with make_sessionmaker(make_engine(stack.settings.database_url))() as s:
        return list(s.scalars(select(Policy.kind).where(Policy.run_id == run_id)).all())


@pytest.fixture
def stack(pg_url: str, tmp_path: Path) -> Iterator[Stack]:
    _clean(pg_url)
    s = Stack(pg_url, tmp_path)
    yield s
    s.close()


def test_a_paused_worker_is_fenced_out_and_never_writes_beside_the_next_run(stack: Stack) -> None:
    """Case 1: SIGSTOP the training's worker past its lease; the reaper fails the training, the other
    worker runs the queued correction; after SIGCONT the old job makes no write and saves no policy."""
    train = stack.train(400, step_delay_s=0.03)
    deadline = time.monotonic() + 30
    while stack.transitions(train) < 5 and time.monotonic() < deadline:
        time.sleep(0.1)
    correction = stack.post("/machines/fermi-sim/correct", params={"queue": "true"},
                            json={"optimizer": "cobyla", "max_steps": 40, "seed": 1})
    correction_id = correction.json()["run"]["id"]
    paused = _pid(stack.run(train))
    os.kill(paused, signal.SIGSTOP)
    try:
        assert stack.wait(train, timeout=30)["status"] == "failed"  # reaped: no heartbeat
        stack.wait(correction_id, timeout=60, until=("running", "succeeded", "not_reached"))
        time.sleep(1.0)  # the correction writes while the old holder sleeps
    finally:
        os.kill(paused, signal.SIGCONT)
    done = stack.wait(correction_id, timeout=60)
    assert done["status"] in ("succeeded", "not_reached"), done
    time.sleep(2.0)  # the woken job gets every chance to write
    order = _audit_order(stack, [train, correction_id])
    switches = sum(1 for a, b in itertools.pairwise(order) if a != b)
    assert switches == 1 and order[0] == train, f"two writers on one machine: {order}"
    failed = stack.run(train)
    assert failed["status"] == "failed" and "presumed dead" in failed["error"]
    assert "final" not in _policy_kinds(stack, train)
    assert current_holder(make_engine(stack.settings.database_url), "fermi-sim")[1] == correction_id


class RedisServer:
    """A Redis server of the test's own (no persistence, as deployed), to kill and restart."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1", "--save", "",
                                      "--appendonly", "no"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        client = redis.Redis(port=self.port)
        for _ in range(200):
            try:
                client.ping()
                return
            except redis.exceptions.ConnectionError:
                time.sleep(0.05)
        raise RuntimeError("redis-server did not start")

    def kill(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()  # SIGKILL: no goodbye, no save
            self.proc.wait()


@pytest.fixture
def own_redis() -> Iterator[RedisServer]:
    server = RedisServer()
    server.start()
    yield server
    server.kill()


def test_redis_lost_under_a_training_stops_it_before_its_next_write_and_nothing_stays_queued(
    pg_url: str, tmp_path: Path, own_redis: RedisServer
) -> None:
    """Case 2: kill -9 of Redis during a training: the lease cannot be renewed, the run stops before
    its next write, fails with the reason and saves no final policy. Case 3: while Redis is down,
    creating a run answers 503 and leaves nothing queued; after the restart the machine is free."""
    _clean(pg_url)
    stack = Stack(pg_url, tmp_path, redis_url=own_redis.url, workers=1)
    try:
        train = stack.train(300, step_delay_s=0.03)
        deadline = time.monotonic() + 30
        while stack.transitions(train) < 5 and time.monotonic() < deadline:
            time.sleep(0.1)
        own_redis.kill()
        failed = stack.wait(train, timeout=30)
        assert failed["status"] == "failed" and "lease" in failed["error"], failed
        steps = stack.transitions(train)
        assert steps < 300 and "final" not in _policy_kinds(stack, train)
        r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "budget": 5})
        assert r.status_code == 503 and "could not be queued" in r.json()["detail"], r.text
        r = stack.post("/machines/fermi-sim/correct", json={"optimizer": "cobyla", "max_steps": 5})
        assert r.status_code == 503, r.text
        assert stack.http.get("/runs", params={"status": "queued"}).json()["total"] == 0
        time.sleep(1.0)
        assert stack.transitions(train) == steps  # nothing written after the lease was lost
        own_redis.start()
        # the worker may have died with its Redis; a fresh one joins, as a supervisor would restart it
        stack.workers.append(stack.start_worker())
        done = stack.post("/machines/fermi-sim/correct", params={"wait": 60},
                          json={"optimizer": "cobyla", "max_steps": 30, "seed": 2})
        assert done.status_code == 200 and done.json()["run"]["status"] in ("succeeded", "not_reached"), done.text
    finally:
        stack.close()


def test_a_run_committed_but_never_enqueued_is_reconciled(stack: Stack) -> None:
    """An API that died between the commit and the enqueue (or a Redis restart that lost the queue)
    leaves a queued row no worker knows: the API's reconciler enqueues it again."""
    with make_sessionmaker(make_engine(stack.settings.database_url))() as s:
        run = Run(kind="correct", machine="fermi-sim", algorithm="cobyla", budget=10, options={"seed": 1})
        s.add(run)
        s.commit()
        stranded = run.id
    done = stack.wait(stranded, timeout=40)
    assert done["status"] in ("succeeded", "not_reached") and done["attempts"] == 1, done


def test_a_job_taken_by_a_worker_that_died_before_claiming_is_reconciled(pg_clean: str) -> None:
    """A worker killed between taking the job off the queue and claiming the run (the soak's kills hit
    it): the queue no longer holds the job, no worker runs it; the reconciler enqueues it again.
    The dead worker is played by hand (popping the job id as its BLPOP would): the window is
    milliseconds wide and cannot be hit on purpose otherwise."""
    from service.runs.dispatch import RQDispatcher
    from service.runs.reconcile import reconcile_queued
    from service.settings import Settings
    from tests.service.conftest import REDIS_URL

    settings = Settings(database_url=pg_clean, redis_url=REDIS_URL, queue_prefix=f"bt-reconcile-{os.getpid()}")
    dispatcher = RQDispatcher(settings)
    sessions = make_sessionmaker(make_engine(pg_clean))
    try:
        with sessions() as s:
            run = Run(kind="correct", machine="fermi-sim", algorithm="cobyla", budget=5)
            s.add(run)
            s.commit()
            dispatcher.enqueue(run)
            assert dispatcher.job_state(run) == "pending"
            queue = dispatcher.queues[settings.machine_queue]
            assert dispatcher.redis.lpop(queue.key) is not None  # the worker took it, then died
            assert dispatcher.job_state(run) is None
        later = run.created_at + dt.timedelta(seconds=10)
        assert reconcile_queued(sessions, dispatcher, now=later)["requeued"] == [run.id]
        assert dispatcher.job_state(run) == "pending" and queue.count == 1
    finally:
        for key in dispatcher.redis.scan_iter(f"*{settings.queue_prefix}*"):
            dispatcher.redis.delete(key)
