"""The live machines view: one sampler per machine whatever the number of viewers; while a run holds the
machine its own transitions are the readings (no extra machine read); a view without fresh readings is
stale. Embedded mode on SQLite (the view is memory plus the tables every backend has); with Redis, one
sampler per machine across API processes."""

from __future__ import annotations

import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import redis
from fastapi.testclient import TestClient

from machine_interface.config import get_machine_config
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.live_machines import MachineSampler, RedisShare
from service.settings import Settings
from tests.databases import migrated_sqlite
from tests.service import toy_agent
from tests.service.conftest import REDIS_URL
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"
PERIOD = 0.25  # BEAMTUNE_LIVE_PERIOD_S for these tests (1 s in service), stale after 3 periods


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    with TestClient(create_app(Settings(database_url=url, redis_url=None, live_period_s=PERIOD))) as c:
        yield c


def _view(client: TestClient, **params: Any) -> dict[str, Any]:
    views = {v["name"]: v for v in client.get(f"{API}/machines/live", params=params).json()}
    return views["fermi-sim"]


def _until(client: TestClient, check: Any, timeout: float = 20) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        view = _view(client)
        if check(view):
            return view
        time.sleep(0.05)
    raise AssertionError(f"the live view never got there: {view}")


def test_one_sampler_for_every_viewer_and_a_run_feeds_its_own_readings(client: TestClient) -> None:
    moved = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3}).json()
    idle = _until(client, lambda v: v["latest"] is not None)
    assert idle["holder"] is None and idle["latest"]["source"] == "sampler" and not idle["stale"]
    assert idle["latest"]["raw"] == moved["new_raw"] and idle["threshold"] == 0.95
    # 50 viewers polling as fast as they can for a second: the machine is read once per period, not per viewer
    reads = idle["machine_reads"]
    started = time.monotonic()
    for _ in range(50):
        _view(client)
    for _ in range(200):
        if time.monotonic() - started > 1.0:
            break
        _view(client)
    elapsed = time.monotonic() - started
    assert _view(client)["machine_reads"] - reads <= elapsed / PERIOD + 2

    # a training holds the machine: its transitions feed the view, the sampler reads nothing itself
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 3000, "seed": 0, "verify_episodes": 0,
                                          "params": {"step_delay_s": 0.02}})
    train = r.json()["id"]
    held = _until(client, lambda v: v["holder"] is not None and v["latest"]["source"] == "run")
    reads = held["machine_reads"]
    assert held["holder"]["id"] == train and held["holder"]["text"].startswith(f"run {train} (train quadfit, running")
    time.sleep(6 * PERIOD)
    view = _view(client)
    assert view["machine_reads"] == reads and not view["stale"], view
    run_samples = [s for s in view["samples"] if s["source"] == "run"]
    assert all(s["run_id"] == train for s in run_samples) and len(run_samples) >= 10
    # the view's readings are the run's: the newest sample is a recorded transition's read-back and intensity
    view = _view(client)
    recorded = client.get(f"{API}/runs/{train}/transitions", params={"limit": 1000, "offset": 0}).json()["items"]
    readings = {(t["intensity"], tuple(t["raw_actuators"])) for t in recorded}
    assert all((s["intensity"], tuple(s["raw"])) in readings for s in view["samples"] if s["source"] == "run")
    assert all(s["bound"] is None or s["bound"] <= s["intensity"] + 1e-12 for s in view["samples"])
    since = view["latest"]["time"]
    assert all(s["time"] > since for s in _view(client, since=since)["samples"])

    assert client.post(f"{API}/runs/{train}/cancel").status_code == 202
    wait_run(client, train)
    back = _until(client, lambda v: v["holder"] is None and v["latest"]["source"] == "sampler")
    assert back["machine_reads"] > reads


@pytest.mark.slow
def test_a_run_between_slow_steps_makes_the_view_stale(client: TestClient) -> None:
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 50, "seed": 0, "verify_episodes": 0,
                                          "params": {"step_delay_s": 1.5}})
    train = r.json()["id"]
    fresh = _until(client, lambda v: v["holder"] is not None and v["latest"] and v["latest"]["source"] == "run")
    assert fresh["age_s"] < 1.5
    stale = _until(client, lambda v: v["stale"], timeout=5)
    assert stale["holder"]["id"] == train and stale["age_s"] > stale["stale_after_s"] == 3 * PERIOD
    assert stale["machine_reads"] == fresh["machine_reads"]  # stale, yet no read beside the run
    client.post(f"{API}/runs/{train}/cancel")
    wait_run(client, train)


def test_one_sampler_per_machine_across_processes_with_redis(tmp_path: Path) -> None:
    """Two API processes (two apps, two sets of samplers, one Redis): one of them reads the machine, both
    show the same readings; when it stops, the other takes the lease and goes on."""
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    client = redis.Redis.from_url(REDIS_URL)
    prefix = f"live-test-{uuid.uuid4().hex[:8]}"
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    config = get_machine_config("fermi-sim")

    def sampler() -> MachineSampler:
        return MachineSampler(config, engine, sessions, period_s=PERIOD,
                              share=RedisShare(client, prefix, "fermi-sim", lease_s=3 * PERIOD))

    first, second = sampler(), sampler()
    try:
        for _ in range(6):
            first.tick()
            second.tick()
        assert first.leading and not second.leading
        assert (first.machine_reads, second.machine_reads) == (6, 0)
        assert [s.time for s in first.samples] == [s.time for s in second.samples] and len(first.samples) == 6
        first.share.release()  # what a stopping sampler does (nobody looks at it any more)
        for _ in range(3):
            second.tick()
        assert second.leading and second.machine_reads == 3 and len(second.samples) == 9
        first.tick()  # the lease is taken: the first one follows now, and catches up from the stream
        assert not first.leading and first.machine_reads == 6
        assert [s.time for s in first.samples] == [s.time for s in second.samples]
    finally:
        client.delete(*client.keys(f"{prefix}:*") or [f"{prefix}:none"])


def test_two_api_processes_sample_a_watched_machine_once(tmp_path: Path) -> None:
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    prefix = f"live-test-{uuid.uuid4().hex[:8]}"
    settings = Settings(database_url=url, redis_url=REDIS_URL, queue_prefix=prefix, live_period_s=PERIOD)
    try:
        with TestClient(create_app(settings)) as a, TestClient(create_app(settings)) as b:
            started = time.monotonic()
            while time.monotonic() - started < 8 * PERIOD:
                _view(a)
                _view(b)
                time.sleep(0.02)
            elapsed = time.monotonic() - started
            va, vb = _view(a), _view(b)
            reads = va["machine_reads"] + vb["machine_reads"]
            assert 0 in (va["machine_reads"], vb["machine_reads"]), (va["machine_reads"], vb["machine_reads"])
            assert 1 <= reads <= elapsed / PERIOD + 2
            # the same readings in both (the follower may be a tick behind the leader)
            ta, tb = ([s["time"] for s in v["samples"]] for v in (va, vb))
            shorter, longer = sorted((ta, tb), key=len)
            assert len(shorter) >= 3 and longer[:len(shorter)] == shorter and len(longer) - len(shorter) <= 2
    finally:
        client = redis.Redis.from_url(REDIS_URL)
        client.delete(*client.keys(f"{prefix}:*") or [f"{prefix}:none"])
