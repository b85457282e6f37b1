"""/health and /metrics through a Redis restart and a database outage.

Before: after a Redis restart (no persistence, so every key is gone) /health listed `workers: []`
while the worker was alive and working, because an RQ worker never registers again; /metrics
answered 500 while Redis (or the database) was down. Now both answer, degraded, during the outage
and are back to ok by themselves within seconds of its end.

The Redis here is the test's own server on a free port (killed with SIGKILL and restarted on the
same port); the database outage is real too: the test's own PostgreSQL database stops taking
connections (ALLOW_CONNECTIONS false, its sessions terminated), then takes them again.
"""

from __future__ import annotations

import datetime as dt
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import psycopg
import pytest
import redis
from fastapi.testclient import TestClient
from sqlalchemy import update
from sqlalchemy.exc import DBAPIError

from service import auth
from service.api.app import create_app
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.settings import AuthSettings, Settings
from tests.service.conftest import PG_ADMIN, _pg_url
from tests.service.test_workers import Stack, _free_port

pytestmark = [pytest.mark.slow,
              pytest.mark.skipif(shutil.which("redis-server") is None, reason="needs the redis-server binary")]


def _until(condition: Callable[[], Any], timeout: float, what: str) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"{what}: not within {timeout} s")
        time.sleep(0.1)


class OwnRedis:
    """A redis-server of the test's own, without persistence (as deployed): a restart forgets every key."""

    def __init__(self, tmp: Path) -> None:
        self.port, self.tmp = _free_port(), tmp
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        log = (self.tmp / "redis.log").open("ab")
        self.proc = subprocess.Popen(["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                                      "--save", "", "--appendonly", "no"], stdout=log, stderr=subprocess.STDOUT)
        client = redis.Redis.from_url(self.url, socket_timeout=1)
        _until(lambda: self._pings(client), 10, "redis-server start")

    @staticmethod
    def _pings(client: redis.Redis) -> bool:
        try:
            return bool(client.ping())
        except redis.exceptions.ConnectionError:
            return False

    def kill(self) -> None:
        assert self.proc is not None
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


@pytest.fixture
def own_redis(tmp_path: Path) -> Iterator[OwnRedis]:
    server = OwnRedis(tmp_path)
    server.start()
    yield server
    if server.proc is not None and server.proc.poll() is None:
        server.kill()


def _up(metrics: str, component: str) -> float:
    line = next(line for line in metrics.splitlines() if line.startswith(f'beamtune_up{{component="{component}"}}'))
    return float(line.split()[-1])


def test_health_and_metrics_through_a_redis_restart(pg_clean: str, own_redis: OwnRedis, tmp_path: Path) -> None:
    stack = Stack(pg_clean, tmp_path, redis_url=own_redis.url, workers=1)
    try:
        run_id = stack.train(5000, step_delay_s=0.01)
        stack.wait(run_id, until=("running",))
        worker = f"{stack.prefix}:{stack.workers[0].pid}"  # the name toy_cli gives it
        assert [w["name"] for w in stack.http.get("/health").json()["workers"]] == [worker]

        own_redis.kill()
        health = stack.http.get("/health")
        assert health.status_code == 200, health.text
        assert health.json()["status"] == "degraded" and health.json()["redis"]["ok"] is False
        metrics = httpx.get(f"{stack.url}/metrics", timeout=10)
        assert metrics.status_code == 200, metrics.text
        assert _up(metrics.text, "redis") == 0 and _up(metrics.text, "database") == 1
        assert "beamtune_runs{" in metrics.text  # the SQL metrics are still there

        own_redis.start()  # same port, no keys: every worker registration is gone
        start = time.monotonic()
        listed = _until(lambda: [w["name"] for w in stack.http.get("/health").json()["workers"]], 10,
                        "the worker listed again after the Redis restart")
        assert listed == [worker] and time.monotonic() - start < 5
        health = stack.http.get("/health").json()
        assert health["status"] == "ok" and health["redis"]["ok"] is True, health
        # RQ's own words ("busy", or "idle" once the training ended for the lost lease), not "WorkerStatus.IDLE"
        assert [w["state"] in ("busy", "idle") for w in health["workers"]] == [True], health
        assert stack.workers[0].poll() is None, "the worker process died in the outage"
        assert _up(httpx.get(f"{stack.url}/metrics", timeout=10).text, "redis") == 1
        # a killed worker is listed as lost once it has not beaten for a staleness period, not as busy
        stack.workers[0].send_signal(signal.SIGKILL)
        stack.workers[0].wait(10)
        health = _until(lambda: (h := stack.http.get("/health").json())["lost_workers"] and h, 30,
                        "the killed worker listed as lost")
        assert health["workers"] == [] and health["status"] == "degraded", health
        assert [w["name"] for w in health["lost_workers"]] == [worker]
        assert health["lost_workers"][0]["state"].startswith("lost: no heartbeat since "), health
    finally:
        stack.close()


@pytest.fixture
def own_database() -> Iterator[tuple[str, str]]:
    """A migrated PostgreSQL database of the test's own: (its name, its URL)."""
    name = f"beamtune_test_outage_{os.getpid()}"
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        conn.execute(f"CREATE DATABASE {name}")
    url = _pg_url(name)
    migrate.upgrade(url)
    yield name, url
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"ALTER DATABASE {name} ALLOW_CONNECTIONS true")
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")


def _database_down(name: str, down: bool) -> None:
    with psycopg.connect(PG_ADMIN, autocommit=True) as conn:
        conn.execute(f"ALTER DATABASE {name} ALLOW_CONNECTIONS {'false' if down else 'true'}")
        if down:
            conn.execute("SELECT pg_terminate_backend(pid) FROM pg_stat_activity WHERE datname = %s", (name,))


def test_health_and_metrics_through_a_database_outage(own_database: tuple[str, str]) -> None:
    name, url = own_database
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        _, token = auth.create_key(session, "scraper", "viewer")
    engine.dispose()
    app = create_app(Settings(database_url=url, redis_url=None, auth=AuthSettings(disabled=False)))
    key = {"Authorization": f"Bearer {token}"}
    with TestClient(app) as client:
        assert client.get("/metrics", headers=key).status_code == 200  # the key is checked once, and cached
        _database_down(name, True)
        try:
            health = client.get("/health")
            assert health.status_code == 200 and health.json()["status"] == "degraded", health.text
            assert health.json()["database"]["ok"] is False
            time.sleep(2.1)  # past the key cache (deps.KEY_CACHE_S): the key cannot be read now
            metrics = client.get("/metrics", headers=key)
            assert metrics.status_code == 200, metrics.text
            assert _up(metrics.text, "database") == 0 and "beamtune_runs{" not in metrics.text
            runs = client.get("/api/v1/runs", headers=key)
            assert runs.status_code == 503 and "database is unavailable" in runs.json()["detail"], runs.text
            unknown = client.get("/metrics", headers={"Authorization": "Bearer bt_never-issued"})
            assert unknown.status_code == 503, unknown.text  # an unchecked key is not let in meanwhile
        finally:
            _database_down(name, False)
        _until(lambda: client.get("/health").json()["status"] == "ok", 10, "/health ok after the outage")
        metrics = client.get("/metrics", headers=key)
        assert metrics.status_code == 200 and _up(metrics.text, "database") == 1
        assert client.get("/api/v1/runs", headers=key).status_code == 200


def _running_run(url: str, heartbeat_age_s: float) -> int:
    from service.db.models import Run, RunStatus, utcnow

    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="quadfit", status=RunStatus.RUNNING, worker="w",
                  attempts=1, started_at=utcnow(), heartbeat_at=utcnow() - dt.timedelta(seconds=heartbeat_age_s))
        session.add(run)
        session.commit()
        run_id = int(run.id)
    engine.dispose()
    return run_id


def test_runs_are_not_reaped_for_beats_missed_while_the_database_was_away(own_database: tuple[str, str]) -> None:
    """After an outage every heartbeat is old: its workers could not write one. The reaper failed their
    runs as "stopped sending heartbeats" while the workers lived; now it waits a staleness period first."""
    from service.db.models import Run
    from service.runs.lifecycle import reap_stale_runs

    name, url = own_database
    stale_s = 1.0
    run_id = _running_run(url, heartbeat_age_s=0)
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    _database_down(name, True)
    try:
        with pytest.raises(DBAPIError):
            reap_stale_runs(sessions, stale_s)
    finally:
        _database_down(name, False)
    with sessions() as session:  # the beats missed during the outage
        session.execute(update(Run).where(Run.id == run_id).values(heartbeat_at=Run.heartbeat_at - dt.timedelta(
            seconds=10)))
        session.commit()
    assert reap_stale_runs(sessions, stale_s) == []  # the living have not had a period to beat yet
    time.sleep(stale_s + 0.2)
    assert reap_stale_runs(sessions, stale_s) == [run_id]  # no beat since: presumed dead
    engine.dispose()


def test_a_job_writes_its_own_end_once_the_database_is_back(own_database: tuple[str, str]) -> None:
    """A run that ended while the database was away was left `running` for the reaper to fail with the
    wrong reason; the job now waits for the database to take its end."""
    from service.db.models import Run, RunStatus
    from service.runs.lifecycle import RunJob
    from service.runs.line import Claim

    name, url = own_database
    run_id = _running_run(url, heartbeat_age_s=0)
    engine = make_engine(url)
    job = RunJob(run_id, engine, Settings(database_url=url, redis_url=None))
    job.adopt(Claim(run_id, "w", 1))
    _database_down(name, True)
    back = threading.Timer(1.5, _database_down, args=(name, False))
    back.start()
    try:
        job.finish(RunStatus.SUCCEEDED, metrics={"steps": 3})
    finally:
        back.join()
    with make_sessionmaker(engine)() as session:
        run = session.get_one(Run, run_id)
        assert (run.status, run.metrics, run.error) == (RunStatus.SUCCEEDED, {"steps": 3}, None)
    engine.dispose()


def test_a_worker_lives_through_a_redis_outage_idle_or_ending_a_job(pg_clean: str, own_redis: OwnRedis,
                                                                     tmp_path: Path) -> None:
    """All three workers of a chaos soak exited at its first Redis restart ("could not register its death",
    exit 0): rq marks a worker idle before its dequeue's own wait for Redis, and with Redis down that write
    ended the worker whose job had just stopped (its lease was lost with Redis)."""
    stack = Stack(pg_clean, tmp_path, redis_url=own_redis.url, workers=1)
    try:
        worker = f"{stack.prefix}:{stack.workers[0].pid}"
        training = stack.train(5000, step_delay_s=0.01)
        stack.wait(training, until=("running",))
        for busy in (True, False):  # the outage ends the training's job; the next finds the worker listening
            own_redis.kill()
            if busy:
                _until(lambda: stack.run(training)["status"] == "failed", 60, "the training stopped by the lost lease")
            time.sleep(3)  # Redis stays down past the job's end: the worker goes back to its queue meanwhile
            own_redis.start()
            _until(lambda: [w["name"] for w in stack.http.get("/health").json()["workers"]] == [worker], 30,
                   "the worker listed again after the Redis restart")
            assert stack.workers[0].poll() is None, "the worker exited in the outage"
        run_id = stack.train(5)
        assert stack.wait(run_id, timeout=60)["status"] == "succeeded"
    finally:
        stack.close()
