"""Background loops survive every error of a tick: the scheduler across a real database outage and past a
schedule whose machine left the machines file, the API's reaper across an outage; each failure is logged as
one line and backed off, and /health says what the loops are doing.

The outage is real: the test's own PostgreSQL database stops taking connections (ALLOW_CONNECTIONS false,
its sessions terminated), then takes them again. Jobs go to the test Redis (DB 5) under a queue prefix of
the test's own, where no worker takes them: the tests are about firing, not running. Every wait polls
with a generous timeout, so a slow machine only makes them slower.
"""

from __future__ import annotations

import datetime as dt
import logging
import os
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient
from sqlalchemy import select

from machine_interface.config import get_machine_config
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run, RunStatus, Schedule, utcnow
from service.live_machines import MachineSampler, RedisShare
from service.loops import TickGuard, run_every
from service.runs.dispatch import RQDispatcher
from service.runs.requests import ScheduleOptions
from service.scheduler import Scheduler, SchedulerHeartbeat, heartbeat_key, run_forever, scheduler_status
from service.settings import Settings
from tests.control_systems import toml_file
from tests.databases import migrated_sqlite
from tests.service.conftest import REDIS_URL
from tests.service.test_outages import _database_down, own_database  # noqa: F401 (a fixture)

API = "/api/v1"
HOUR = dt.timedelta(hours=1)


def _until(condition: Callable[[], Any], what: str, timeout: float = 30.0) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.05)


@pytest.fixture
def prefix() -> Iterator[str]:
    """A queue prefix of the test's own; its RQ queues, jobs and the scheduler's heartbeat go afterwards."""
    name = f"bt-loops-{uuid.uuid4().hex[:10]}"
    yield name
    client = redis.Redis.from_url(REDIS_URL)
    keys = list(client.scan_iter(f"*{name}*"))
    if keys:
        client.delete(*keys)
    client.srem("rq:queues", *(f"rq:queue:{name}-{kind}" for kind in ("machine", "offline")))


def _add_schedule(sessions: Any, name: str, machine: str, due: dt.datetime) -> int:
    with sessions() as session:
        schedule = Schedule(name=name, machine=machine, cron="0 * * * *", algorithm="naf2", budget=60, params={},
                            options=ScheduleOptions(seed=0).stored(), next_due_at=due)
        session.add(schedule)
        session.commit()
        return schedule.id


def _fired(sessions: Any, schedule_id: int) -> list[int]:
    with sessions() as session:
        return list(session.scalars(select(Run.id).where(Run.schedule_id == schedule_id)))


class _Loop:
    """`run_forever` in a thread, as `beamtune scheduler` runs it, on a clock the test moves."""

    def __init__(self, scheduler: Scheduler, heartbeat: SchedulerHeartbeat | None) -> None:
        self.now = utcnow()
        self.stop = threading.Event()
        self.guard = TickGuard("scheduler", logging.getLogger("beamtune.scheduler"), first_backoff_s=0.05,
                               max_backoff_s=0.4)
        self.thread = threading.Thread(target=run_forever, args=(scheduler, 0.05, self.stop),
                                       kwargs={"clock": lambda: self.now, "heartbeat": heartbeat,
                                               "guard": self.guard}, daemon=True)

    def __enter__(self) -> _Loop:
        self.thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=10)

    def ticks_past(self, n: int) -> None:
        """Wait for `n` more ticks, so what the test checks next was there for several of them."""
        start = self.guard.ticks
        _until(lambda: self.guard.ticks >= start + n, f"{n} scheduler ticks")


@pytest.mark.slow
def test_the_scheduler_survives_a_database_outage_and_fires_after_it(
        own_database: tuple[str, str], prefix: str, caplog: pytest.LogCaptureFixture) -> None:  # noqa: F811
    name, url = own_database
    settings = Settings(database_url=url, redis_url=REDIS_URL, queue_prefix=prefix)
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    client = redis.Redis.from_url(REDIS_URL)
    schedule = _add_schedule(sessions, "nightly", "fermi-sim", utcnow() + HOUR)  # not due yet
    caplog.set_level(logging.WARNING, logger="beamtune.scheduler")
    with _Loop(Scheduler(sessions, RQDispatcher(settings), settings), SchedulerHeartbeat(client, prefix)) as loop:
        loop.ticks_past(3)
        assert loop.guard.failures == 0 and _fired(sessions, schedule) == []
        _database_down(name, True)
        try:
            _until(lambda: loop.guard.failures >= 4, "failed ticks while the database is down")
            status = scheduler_status(client.get(heartbeat_key(prefix)))
            assert status["alive"] and status["failures"] >= 1 and "OperationalError" in status["last_error"]
            assert loop.thread.is_alive()
            loop.now += 2 * HOUR  # the schedule falls due during the outage
        finally:
            _database_down(name, False)
        _until(lambda: _fired(sessions, schedule), "the schedule fired after the outage")
        loop.ticks_past(2)
        assert loop.thread.is_alive() and loop.guard.failures == 0 and len(_fired(sessions, schedule)) == 1
        status = scheduler_status(client.get(heartbeat_key(prefix)))
        assert status["alive"] and status["failures"] == 0 and "why" not in status
    failed = [r.getMessage() for r in caplog.records if "tick failed" in r.getMessage()]
    assert failed and all("OperationalError" in line and "\n" not in line for line in failed)
    assert any("ticks good again" in r.getMessage() for r in caplog.records)
    engine.dispose()


def test_a_schedule_on_a_vanished_machine_is_skipped_and_reported(
        pg_clean: str, prefix: str, tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    machines = [{"name": "fermi-sim", "backend": "fermi_sim"}, {"name": "linac-b", "backend": "fermi_sim"}]
    machines_file = toml_file(tmp_path / "machines.toml", machines)
    settings = Settings(database_url=pg_clean, redis_url=REDIS_URL, queue_prefix=prefix, machines=str(machines_file))
    engine = make_engine(pg_clean)
    sessions = make_sessionmaker(engine)
    client = redis.Redis.from_url(REDIS_URL)
    caplog.set_level(logging.WARNING, logger="beamtune.scheduler")
    with TestClient(create_app(settings)) as api:
        ids = {}
        for schedule_name, machine in (("main-line", "fermi-sim"), ("b-line", "linac-b")):
            r = api.post(f"{API}/schedules", json={"name": schedule_name, "machine": machine, "cron": "0 * * * *",
                                                   "algorithm": "naf2", "budget": 60})
            assert r.status_code == 201, r.text
            assert r.json()["problem"] is None
            ids[machine] = r.json()["id"]
        toml_file(machines_file, machines[:1])  # linac-b leaves the machines file
        with _Loop(Scheduler(sessions, RQDispatcher(settings), settings), SchedulerHeartbeat(client, prefix)) as loop:
            loop.now += 2 * HOUR  # both are due
            _until(lambda: _fired(sessions, ids["fermi-sim"]), "the other schedule fired")
            loop.ticks_past(5)
            assert loop.thread.is_alive() and loop.guard.failures == 0
            assert _fired(sessions, ids["linac-b"]) == [] and len(_fired(sessions, ids["fermi-sim"])) == 1
            problem = "machine 'linac-b' is not in the machines file; the schedule is skipped"
            logged = [r.getMessage() for r in caplog.records if "linac-b" in r.getMessage()]
            assert logged == [f"schedule 'b-line' (id {ids['linac-b']}): {problem}"]  # once, not every tick
            with sessions() as session:  # skipped, its due time moved on: no burst when the machine is back
                due_at = session.get_one(Schedule, ids["linac-b"]).next_due_at
                assert due_at is not None and due_at > loop.now
            shown = {s["machine"]: s["problem"] for s in api.get(f"{API}/schedules").json()}
            assert shown == {"fermi-sim": None, "linac-b": problem}
            health = api.get("/health").json()
            assert health["status"] == "degraded"
            assert health["schedules"] == {"enabled": 2, "skipped": [
                {"id": ids["linac-b"], "name": "b-line", "machine": "linac-b", "problem": problem}]}
            assert health["scheduler"]["alive"] and health["scheduler"]["skipped"] == {str(ids["linac-b"]): problem}

            toml_file(machines_file, machines)  # back in the file: reported once, and it fires when next due
            _until(lambda: any("fires again" in r.getMessage() for r in caplog.records), "the problem cleared")
            loop.now += HOUR
            _until(lambda: _fired(sessions, ids["linac-b"]), "the schedule fired once its machine was back")
        assert [s["problem"] for s in api.get(f"{API}/schedules").json()] == [None, None]
    engine.dispose()


@pytest.mark.slow
def test_the_api_reaper_survives_a_database_outage(own_database: tuple[str, str]) -> None:  # noqa: F811
    name, url = own_database
    app = create_app(Settings(database_url=url, redis_url=None, stale_after_s=1.0))
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)

    def status(run_id: int) -> str:
        with sessions() as session:
            return session.get_one(Run, run_id).status

    with TestClient(app) as api:
        reaper = app.state.beamtune.reaper
        _until(lambda: reaper.ticks >= 2, "reaper ticks")
        _database_down(name, True)
        try:
            _until(lambda: reaper.failures >= 2, "failed reaper ticks while the database is down")
            health = api.get("/health").json()
            assert health["status"] == "degraded" and health["reaper"]["failures"] >= 2
            assert "OperationalError" in health["reaper"]["last_error"]
        finally:
            _database_down(name, False)
        with sessions() as session:  # a run whose worker died: the reaper, back at work, fails it
            run = Run(kind="train", machine="fermi-sim", algorithm="naf2", status=RunStatus.RUNNING,
                      started_at=utcnow() - HOUR, heartbeat_at=utcnow() - HOUR)
            session.add(run)
            session.commit()
        _until(lambda: status(run.id) == RunStatus.FAILED, "the stale run reaped")
        _until(lambda: reaper.failures == 0, "a good reaper tick")
        assert api.get("/health").json()["reaper"] == {"ok": True, "failures": 0, "last_error": reaper.last_error}
    engine.dispose()


@pytest.mark.slow
def test_beamtune_scheduler_keeps_running_past_a_schedule_whose_machine_left_the_file(tmp_path: Path) -> None:
    """The process as deployed: it used to exit at every start (RunSpecError), so a restart policy crash-looped."""
    url = migrated_sqlite(tmp_path / "beamtune.db")
    sessions = make_sessionmaker(make_engine(url))
    schedule = _add_schedule(sessions, "retired-line", "retired", utcnow() - HOUR)
    machines = toml_file(tmp_path / "machines.toml", [{"name": "fermi-sim", "backend": "fermi_sim"}])
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(PYTHONPATH=str(Path(__file__).resolve().parents[2]), BEAMTUNE_DATABASE_URL=url,
               BEAMTUNE_MACHINES=str(machines))
    proc = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "scheduler", "--interval", "0.2"], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        def moved_on() -> bool:
            with sessions() as session:
                due_at = session.get_one(Schedule, schedule).next_due_at
                return due_at is not None and due_at.replace(tzinfo=dt.UTC) > utcnow()

        _until(moved_on, "the schedule skipped (its next due time moved on)", timeout=60)
        time.sleep(1.0)  # a few more ticks at 0.2 s; the process must still be there after them
        assert proc.poll() is None, proc.stderr.read() if proc.stderr else ""
        assert _fired(sessions, schedule) == []
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    lines = [line for line in err.splitlines() if "not in the machines file" in line]
    assert len(lines) == 1 and "schedule 'retired-line'" in lines[0], err


def test_a_live_sampler_goes_on_past_a_stream_entry_it_cannot_read(
        tmp_path: Path, prefix: str, caplog: pytest.LogCaptureFixture) -> None:
    """An entry another version of the API wrote to the shared stream (a rolling upgrade): the sampler's
    thread ended at it at every start, and the view never showed a reading."""
    url = migrated_sqlite(tmp_path / "beamtune.db")
    engine = make_engine(url)
    client = redis.Redis.from_url(REDIS_URL)
    share = RedisShare(client, prefix, "fermi-sim", lease_s=1.0)
    client.xadd(share.stream_key, {"s": '{"time": 1.0, "reading": [0.5]}'})  # not a Sample of this version
    sampler = MachineSampler(get_machine_config("fermi-sim"), engine, make_sessionmaker(engine), period_s=0.1,
                             share=share)
    try:
        view = _until(lambda: (v := sampler.view())["latest"] is not None and v, "a reading in the view")
        assert view["error"] is None and view["latest"]["source"] == "sampler"
        sampler.view()
        time.sleep(0.5)  # a few more ticks: the entry is passed once, not read again
        assert sampler._thread is not None and sampler._thread.is_alive()
        skipped = [r.getMessage() for r in caplog.records if "is not a sample" in r.getMessage()]
        assert len(skipped) == 1 and "TypeError" in skipped[0], skipped
    finally:
        sampler.stop()
        engine.dispose()


def test_a_tick_guard_backs_off_doubling_to_its_cap_and_resets_after_a_good_tick(
        caplog: pytest.LogCaptureFixture) -> None:
    guard = TickGuard("test loop", logging.getLogger("beamtune.test"))
    outcomes = iter([ValueError("bad\nsecond line"), *[ValueError("bad")] * 6, None, KeyError("k"), None])

    def tick() -> None:
        outcome = next(outcomes)
        if outcome is not None:
            raise outcome

    delays = []
    with caplog.at_level(logging.DEBUG, logger="beamtune.test"):
        for _ in range(10):
            guard.run(tick)
            delays.append(guard.delay(0.5))
    assert delays == [1, 2, 4, 8, 16, 30, 30, 0.5, 1, 0.5]
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert warnings[0].getMessage() == "test loop: tick failed (ValueError: bad); backing off 1 s (1 in a row)"
    # the traceback once per exception type at warning, then at debug only
    assert [bool(r.exc_info) for r in warnings if "tick failed" in r.getMessage()] == [
        True, False, False, False, False, False, False, True]
    assert "ticks good again after 7 failed" in warnings[7].getMessage()
    assert guard.failures == 0 and guard.last_error == "KeyError: 'k'"
    # a loop whose every tick raises does not end; stop ends it
    stop = threading.Event()
    seen: list[bool] = []

    def failing() -> None:
        if len(seen) >= 3:
            stop.set()
        raise RuntimeError("always")

    run_every(TickGuard("failing", logging.getLogger("beamtune.test"), first_backoff_s=0.01, max_backoff_s=0.01),
              failing, 0.0, stop, after=seen.append)
    assert seen == [False, False, False, False]


def test_the_scheduler_heartbeat_is_alive_until_its_next_tick_is_overdue() -> None:
    beat = ('{"at": 1000.0, "host": "h", "pid": 7, "interval_s": 5.0, "next_tick_in_s": 5.0, "failures": 0, '
            '"last_error": null, "last_ok": 1000.0, "skipped": {}}')
    assert scheduler_status(beat, now=1014.0)["alive"]  # its interval plus a grace of max(10 s, 2 intervals)
    late = scheduler_status(beat, now=1016.0)
    assert not late["alive"] and late["why"] == "no tick for 16 s (the next was due 5 s after the last)"
    failing = scheduler_status(beat.replace('"failures": 0', '"failures": 3').replace(
        '"last_error": null', '"last_error": "OperationalError: gone"'), now=1001.0)
    assert failing["alive"] and failing["why"] == "its last 3 ticks failed (OperationalError: gone)"
    assert not scheduler_status(None)["alive"] and not scheduler_status("{}")["alive"]
