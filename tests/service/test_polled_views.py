"""The polled GETs' shared answers (service.api.polled_views): fresh enough, dropped by this process's own
writes, off at 0."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import update

from service.api.app import create_app
from service.api.polled_views import PolledViews
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run, RunStatus
from service.settings import Settings

API = "/api/v1"


def _client(db_url: str, poll_cache_s: float) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None, poll_cache_s=poll_cache_s))) as c:
        yield c


@pytest.fixture
def shared(db_url: str) -> Iterator[TestClient]:
    yield from _client(db_url, poll_cache_s=5)


def _add_run(db_url: str, status: str) -> int:
    engine = make_engine(db_url)
    with make_sessionmaker(engine)() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="naf2", status=status,
                  progress={"steps": 10, "budget": 100})
        session.add(run)
        session.commit()
        run_id = run.id
    engine.dispose()
    return run_id


def _set_progress(db_url: str, run_id: int, steps: int) -> None:
    """What a worker in another process does to the row."""
    engine = make_engine(db_url)
    with engine.begin() as conn:
        conn.execute(update(Run).where(Run.id == run_id).values(progress={"steps": steps, "budget": 100}))
    engine.dispose()


def test_a_run_poll_is_shared_until_it_expires_and_a_cancel_here_drops_it(shared: TestClient, db_url: str) -> None:
    run_id = _add_run(db_url, RunStatus.QUEUED)
    first = shared.get(f"{API}/runs/{run_id}")
    assert first.status_code == 200 and first.json()["progress"]["steps"] == 10
    _set_progress(db_url, run_id, 20)
    # another process's write is seen once the shared answer expires (5 s here), not before
    assert shared.get(f"{API}/runs/{run_id}").json()["progress"]["steps"] == 10
    # this process's own write drops it: the caller that cancelled sees the cancel at once
    assert shared.post(f"{API}/runs/{run_id}/cancel").status_code == 202
    again = shared.get(f"{API}/runs/{run_id}").json()
    assert again["status"] == "cancelled" and again["progress"]["steps"] == 20
    assert shared.get(f"{API}/runs/{run_id + 1000}").status_code == 404  # a miss is not kept as an answer


def test_a_fault_here_drops_the_machine_view(shared: TestClient) -> None:
    before = shared.get(f"{API}/machines/fermi-sim/state")
    assert before.status_code == 200
    target = [0.2, 0.8, 0.3, 0.7]
    assert shared.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "state": target}).status_code == 200
    after = shared.get(f"{API}/machines/fermi-sim/state").json()
    assert after["state"] == pytest.approx(target, abs=1e-6)
    assert before.json()["state"] != pytest.approx(target, abs=1e-6)


def test_zero_reads_anew_every_time(db_url: str) -> None:
    run_id = _add_run(db_url, RunStatus.SUCCEEDED)
    for client in _client(db_url, poll_cache_s=0):
        assert client.get(f"{API}/runs/{run_id}").json()["progress"]["steps"] == 10
        _set_progress(db_url, run_id, 30)
        assert client.get(f"{API}/runs/{run_id}").json()["progress"]["steps"] == 30


def test_answers_expire_and_stay_bounded() -> None:
    views = PolledViews(ttl_s=0.05, max_entries=3)
    views.put(("run", 1), b"a")
    assert views.get(("run", 1)) == b"a"
    time.sleep(0.06)
    assert views.get(("run", 1)) is None
    for i in range(10):
        views.put(("run", i), b"x")
    assert len(views._entries) <= 3 and views.get(("run", 9)) == b"x"
    off = PolledViews(ttl_s=0)
    off.put(("run", 1), b"a")
    assert off.get(("run", 1)) is None
