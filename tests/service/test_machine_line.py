"""A machine's line is decided in SQL (service.runs.line): the order, the claim, the stall report, and
the deadlock it removes, shown with a real `rq` worker; and one's own cancel or resume is seen at once."""

from __future__ import annotations

import datetime as dt
import itertools
import os
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import redis
import sqlalchemy as sa
from fastapi.testclient import TestClient
from sqlalchemy import Engine, select, update

from machine_interface.errors import FencedOut
from service.api.app import create_app
from service.api.polled_views import PolledViews
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Run, RunStatus, utcnow
from service.fencing import SqlWriteGuard, claim_machine
from service.runs.lifecycle import reap_stale_runs
from service.runs.line import claim_turn, first_in_line, machine_line, stalled_machines
from service.settings import Settings
from tests.service.conftest import REDIS_URL, runs_at_0007

API = "/api/v1"
T0 = dt.datetime(2026, 12, 25, 12, 0, tzinfo=dt.UTC)


@pytest.fixture
def engine(db_url: str) -> Iterator[Engine]:
    engine = make_engine(db_url)
    yield engine
    engine.dispose()


def _add(engine: Engine, kind: str, status: str, queued_s: float, **values: Any) -> int:
    with make_sessionmaker(engine)() as session:
        run = Run(kind=kind, machine="fermi-sim", algorithm="quadfit" if kind == "train" else "cobyla",
                  status=status, queued_at=T0 + dt.timedelta(seconds=queued_s), **values)
        session.add(run)
        session.commit()
        return int(run.id)


def _set(engine: Engine, run_id: int, **values: Any) -> None:
    with engine.begin() as connection:
        connection.execute(update(Run).where(Run.id == run_id).values(**values))


def test_the_line_goes_by_queued_time_and_a_resumed_training_goes_behind_earlier_requests(engine: Engine) -> None:
    """The deadlock's order: training A (created first, cancelled, resumed last), B running, correction C
    queued while B ran. Nothing is claimed while B holds the machine, then C, then A: never A before C."""
    a = _add(engine, "train", RunStatus.QUEUED, queued_s=30)  # resumed at +30 s: its queued time is then
    b = _add(engine, "train", RunStatus.RUNNING, queued_s=10, worker="w0")
    c = _add(engine, "correct", RunStatus.QUEUED, queued_s=20)
    assert a < b < c
    assert claim_turn(engine, a, "w1") is None and claim_turn(engine, c, "w1") is None  # B holds the machine
    _set(engine, b, status=RunStatus.SUCCEEDED, finished_at=utcnow())
    claim = claim_turn(engine, a, "w1")  # A's ticket: the worker runs the run whose turn it is
    assert claim is not None and claim.run_id == c and claim.attempt == 1
    assert claim_turn(engine, a, "w2") is None  # C holds it now
    _set(engine, c, status=RunStatus.SUCCEEDED, finished_at=utcnow())
    with make_sessionmaker(engine)() as session:
        assert [r.id for r in machine_line(session, "fermi-sim")] == [a]
        assert first_in_line(session, "fermi-sim").id == a  # type: ignore[union-attr]
    claim = claim_turn(engine, c, "w1")
    assert claim is not None and claim.run_id == a


def test_a_correction_that_preempts_the_running_training_goes_first(engine: Engine) -> None:
    training = _add(engine, "train", RunStatus.RUNNING, queued_s=0, worker="w0")
    waiting = _add(engine, "train", RunStatus.QUEUED, queued_s=1)
    plain = _add(engine, "correct", RunStatus.QUEUED, queued_s=2)
    preempting = _add(engine, "correct", RunStatus.QUEUED, queued_s=3, options={"preempts": training})
    claim = claim_turn(engine, waiting, "w1")
    assert claim is not None and claim.run_id == preempting
    _set(engine, training, status=RunStatus.PAUSED)  # lent the machine at its next step
    assert claim_turn(engine, plain, "w2") is None  # the paused training keeps its place: nothing else starts
    _set(engine, preempting, status=RunStatus.SUCCEEDED, finished_at=utcnow())
    assert claim_turn(engine, plain, "w2") is None
    _set(engine, training, status=RunStatus.SUCCEEDED, finished_at=utcnow())
    claim = claim_turn(engine, plain, "w2")
    assert claim is not None and claim.run_id == waiting  # queued before the plain correction


def test_concurrent_claims_give_a_free_machine_to_one_run(engine: Engine) -> None:
    runs = [_add(engine, "correct", RunStatus.QUEUED, queued_s=i) for i in range(3)]
    claims: list[Any] = []
    barrier = threading.Barrier(6)

    def claim(i: int) -> None:
        barrier.wait()
        claims.append(claim_turn(engine, runs[i % 3], f"w{i}"))

    threads = [threading.Thread(target=claim, args=(i,)) for i in range(6)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(60)
    made = [c for c in claims if c is not None]
    assert len(claims) == 6 and len(made) == 1 and made[0].run_id == runs[0], claims
    with make_sessionmaker(engine)() as session:
        statuses = session.scalars(select(Run.status).where(Run.id.in_(runs)).order_by(Run.id)).all()
    assert statuses == [RunStatus.RUNNING, RunStatus.QUEUED, RunStatus.QUEUED]


def test_a_run_its_own_process_runs_is_claimed_by_that_process_only(engine: Engine) -> None:
    local = _add(engine, "correct", RunStatus.QUEUED, queued_s=0, options={"run_by": "host:1:MainThread"})
    later = _add(engine, "correct", RunStatus.QUEUED, queued_s=1)
    assert claim_turn(engine, later, "worker") is None  # the line waits for the local correction
    assert claim_turn(engine, later, "host:1:MainThread", only=True) is None  # `only`: its own run or nothing
    claim = claim_turn(engine, local, "host:1:MainThread", only=True)
    assert claim is not None and claim.run_id == local


def test_offline_training_needs_no_turn(engine: Engine) -> None:
    from service.db.models import Dataset

    with make_sessionmaker(engine)() as session:
        dataset = Dataset(name="d", format="npz", n_transitions=0, sha256="0" * 64)
        session.add(dataset)
        session.commit()
        dataset_id = dataset.id
    _add(engine, "train", RunStatus.RUNNING, queued_s=0, worker="w0")
    offline = _add(engine, "train", RunStatus.QUEUED, queued_s=1, dataset_id=dataset_id)
    claim = claim_turn(engine, offline, "w1")
    assert claim is not None and claim.run_id == offline


def test_a_machine_with_work_in_line_and_no_progress_is_reported_stalled(engine: Engine) -> None:
    lease = 10.0
    now = T0 + dt.timedelta(seconds=100)
    queued = _add(engine, "correct", RunStatus.QUEUED, queued_s=95)
    with make_sessionmaker(engine)() as session:
        assert stalled_machines(session, lease, now=now) == []  # in line for 5 s: within a lease
        [stall] = stalled_machines(session, lease, now=now + dt.timedelta(seconds=10))
    assert stall.machine == "fermi-sim" and stall.queued == 1 and stall.holder is None and stall.seconds == 15
    holder = _add(engine, "train", RunStatus.RUNNING, queued_s=0, worker="w0",
                  heartbeat_at=now + dt.timedelta(seconds=9))
    with make_sessionmaker(engine)() as session:  # a holder that beats is progress
        assert stalled_machines(session, lease, now=now + dt.timedelta(seconds=10)) == []
        [stall] = stalled_machines(session, lease, now=now + dt.timedelta(seconds=30))
    assert stall.holder == holder and stall.queued == 1
    _set(engine, queued, status=RunStatus.CANCELLED)
    with make_sessionmaker(engine)() as session:
        assert stalled_machines(session, lease, now=now + dt.timedelta(seconds=30)) == []


def test_health_is_degraded_while_a_machine_line_stalls(db_url: str, engine: Engine) -> None:
    """No worker takes the run (its ticket lost, say): the line does not move for longer than a lease."""
    stuck = _add(engine, "correct", RunStatus.QUEUED, queued_s=0)  # queued long ago, nothing holds the machine
    settings = Settings(database_url=db_url, redis_url=None, lock_lease_s=1)
    with TestClient(create_app(settings)) as client:
        _set(engine, stuck, queued_at=utcnow() - dt.timedelta(seconds=60))  # the reconciler runs at start-up
        report = client.get(f"{API}/health").json()
    assert report["status"] == "degraded"
    assert [s["machine"] for s in report["stalled"]] == ["fermi-sim"], report
    assert "1 run(s) in line and no progress for" in report["stalled"][0]["detail"]


# -- the poll cache and one's own writes --------------------------------------------------------
def test_a_read_begun_before_a_drop_cannot_put_its_answer_back() -> None:
    views = PolledViews(ttl_s=5)
    read_at = time.monotonic()
    views.forget(("run", 1))  # this process committed a write to the run
    views.put(("run", 1), b"old", read_at)
    assert views.get(("run", 1)) is None
    views.put(("run", 1), b"new", time.monotonic())
    assert views.get(("run", 1)) == b"new"


def test_ones_own_cancel_and_resume_are_seen_at_once_beside_pollers(db_url: str, engine: Engine) -> None:
    """Three pollers of the run while it is cancelled and resumed, fifteen times: the answer right after the
    202 always shows the write (the entry used to be dropped before the commit, and a poller put it back)."""
    prefix = f"bt-test-line-{os.getpid()}"  # a queue of its own that no worker takes: the run stays in line
    settings = Settings(database_url=db_url, redis_url=REDIS_URL, queue_prefix=prefix, poll_cache_s=0.25)
    stop = threading.Event()
    with TestClient(create_app(settings)) as client:
        run_id = _add(engine, "train", RunStatus.FAILED, queued_s=0, finished_at=utcnow())

        def poll() -> None:
            while not stop.is_set():
                client.get(f"{API}/runs/{run_id}")

        pollers = [threading.Thread(target=poll) for _ in range(3)]
        for poller in pollers:
            poller.start()
        try:
            seen = []
            for _ in range(15):
                assert client.post(f"{API}/runs/{run_id}/resume").status_code == 202
                resumed = client.get(f"{API}/runs/{run_id}").json()
                assert client.post(f"{API}/runs/{run_id}/cancel").status_code == 202
                cancelled = client.get(f"{API}/runs/{run_id}").json()
                seen.append((resumed["status"], cancelled["status"], cancelled["cancel_requested"],
                             cancelled["finished_at"] is not None))
                _set(engine, run_id, status=RunStatus.FAILED, cancel_requested=False)
        finally:
            stop.set()
            for poller in pollers:
                poller.join(30)
            queue = redis.Redis.from_url(REDIS_URL)
            for key in queue.scan_iter(f"*{prefix}*"):
                queue.delete(key)
    assert seen == [("queued", "cancelled", True, True)] * 15, seen


# -- the deadlock, with the service as deployed ---------------------------------------------------
@pytest.mark.slow
def test_the_line_moves_past_a_holder_frozen_inside_a_write_and_its_write_stays_alone(pg_clean: str) -> None:
    """A worker stopped inside a write holds its machine's lease row. Once the reaper has declared its run
    dead the next run is claimed at once, but its fencing token waits for the frozen write's transaction:
    the woken writer finishes that one write, audited, and is fenced out of its next."""
    engine = make_engine(pg_clean)
    holder = _add(engine, "train", "running", 0, heartbeat_at=utcnow(), started_at=utcnow())
    waiting = _add(engine, "correct", "queued", 1)
    token = claim_machine(engine, "fermi-sim", holder, "frozen worker")
    assert token is not None
    guard = SqlWriteGuard(engine, "fermi-sim", holder, token, None, lambda: None)
    frozen = guard.guarded(np.zeros(4), np.ones(4))
    frozen.__enter__()  # the worker stops here: the lease row is locked, its audit row not yet written
    try:
        assert claim_turn(engine, waiting, "other worker") is None  # the machine is held: not its turn yet
        later = utcnow() + dt.timedelta(seconds=60)
        assert reap_stale_runs(make_sessionmaker(engine), stale_after_s=3, now=later) == [holder]
        claim = claim_turn(engine, waiting, "other worker")  # the line moves on while the holder sleeps
        assert claim is not None and claim.run_id == waiting
        assert claim_machine(engine, "fermi-sim", waiting, "other worker") is None  # its token waits for the write
        frozen.__exit__(None, None, None)  # woken: its write ends, audited
        assert claim_machine(engine, "fermi-sim", waiting, "other worker") == token + 1
        with pytest.raises(FencedOut), guard.guarded(np.ones(4), np.zeros(4)):
            pass  # its next write is refused before it reaches the machine
    finally:
        guard.close()
    with engine.connect() as connection:
        assert connection.scalar(select(sa.func.count()).select_from(AuditEvent)) == 1
    engine.dispose()


def test_a_resumed_training_no_longer_deadlocks_the_machine(pg_url: str, tmp_path: Path) -> None:
    """One worker, no outage: train A and cancel it; train B; queue a correction C; resume A. The worker
    used to take C's job after B, wait for A (earlier, queued behind C in Redis) for ever, and leave A
    `queued`. Now all three end by themselves, C before A, and no run waited on a worker while queued."""
    from tests.service.conftest import _truncate
    from tests.service.test_workers import Stack

    engine = make_engine(pg_url)
    _truncate(engine)
    stack = Stack(pg_url, tmp_path, workers=1)
    try:
        a = stack.train(120, step_delay_s=0.02)
        stack.wait(a, until=("running",))
        assert stack.post(f"/runs/{a}/cancel").status_code == 202
        assert stack.wait(a)["status"] == "cancelled"
        b = stack.train(60, step_delay_s=0.02)
        stack.wait(b, until=("running",))
        r = stack.post("/machines/fermi-sim/correct", params={"queue": "true"},
                       json={"optimizer": "cobyla", "max_steps": 20, "seed": 1})
        assert r.status_code == 202, r.text
        c = r.json()["run"]["id"]
        assert stack.post(f"/runs/{a}/resume").status_code == 202
        assert stack.run(c)["status"] == "queued" and stack.run(a)["status"] == "queued"
        done = {run: stack.wait(run, timeout=240) for run in (b, c, a)}
        steps_of_a = stack.transitions(a)  # the resumed training continued where it stopped, to its budget
    finally:
        stack.close()
        engine.dispose()
    assert done[b]["status"] == "succeeded" and done[a]["status"] == "succeeded", done
    assert done[c]["status"] in ("succeeded", "not_reached"), done[c]
    assert steps_of_a == 120
    started = {run: dt.datetime.fromisoformat(done[run]["started_at"]) for run in done}
    ended = {run: dt.datetime.fromisoformat(done[run]["finished_at"]) for run in done}
    assert ended[b] <= started[c] and ended[c] <= started[a], (started, ended)


def test_a_preempting_correction_waits_for_no_worker(pg_url: str, tmp_path: Path) -> None:
    """One worker, busy with a training: a correction that pre-empts it is not left queued until the
    training ends. The training's own worker claims it at the training's next step, runs it to its end
    and goes on with the training; the machine's writes are the training's, the correction's, the
    training's."""
    from tests.service.conftest import _truncate
    from tests.service.test_workers import Stack

    engine = make_engine(pg_url)
    _truncate(engine)
    stack = Stack(pg_url, tmp_path, workers=1)
    try:
        train = stack.train(2000, step_delay_s=0.02)
        deadline = time.monotonic() + 60
        while stack.transitions(train) < 10:
            assert time.monotonic() < deadline, stack.run(train)
            time.sleep(0.05)
        r = stack.post("/machines/fermi-sim/correct", params={"preempt": "true"},
                       json={"optimizer": "cobyla", "max_steps": 10, "seed": 1})
        assert r.status_code == 202, r.text
        correction = stack.wait(r.json()["run"]["id"], timeout=120)
        during = stack.run(train)  # the training has not used its budget: it waited for the correction only
        assert stack.post(f"/runs/{train}/cancel").status_code == 202
        trained = stack.wait(train, timeout=60)
        with make_sessionmaker(engine)() as session:
            writers = session.scalars(select(AuditEvent.run_id).where(AuditEvent.machine == "fermi-sim")
                                      .order_by(AuditEvent.id)).all()
    finally:
        stack.close()
        engine.dispose()
    assert correction["status"] in ("succeeded", "not_reached"), correction
    assert during["status"] in ("running", "paused") and during["progress"]["steps"] < 2000, during
    assert correction["worker"] == trained["worker"]  # the training's worker ran it: no other was free
    assert trained["status"] == "cancelled" and trained["progress"]["preemptions"] == 1, trained
    order = [run for run, _ in itertools.groupby(writers)]
    assert order[:3] == [train, correction["id"], train], order


def test_the_migration_gives_stored_runs_their_created_time_as_queued_time_and_back(database_at_0006: str) -> None:
    from alembic import command

    from service.db import migrate

    url = database_at_0006
    migrate.upgrade(url, "0007")
    engine = make_engine(url)
    runs = runs_at_0007()
    created = [T0 + dt.timedelta(seconds=s) for s in (5, 1)]
    with engine.begin() as conn:
        for when in created:
            conn.execute(runs.insert().values(kind="correct", machine="fermi-sim", algorithm="x", status="queued",
                                              options={}, budget=1, params={}, progress={}, metrics={}, attempts=0,
                                              cancel_requested=False, created_at=when))
    migrate.upgrade(url, "0008")
    with make_sessionmaker(engine)() as session:
        queued = session.scalars(select(Run.queued_at).order_by(Run.id)).all()
        assert [q.replace(tzinfo=dt.UTC) for q in queued] == created
        assert [r.id for r in machine_line(session, "fermi-sim")] == [2, 1]  # the line goes by that time
    command.downgrade(migrate.alembic_config(url), "0007")
    with engine.connect() as conn:
        assert "queued_at" not in [c["name"] for c in sa.inspect(conn).get_columns("runs")]
    engine.dispose()
