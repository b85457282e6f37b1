"""Busy machines: "correct now" on a machine that a run holds, or that an earlier run is queued for,
answers 409 naming that run; `queue=true` queues the correction (202) and its summary says behind
which run. Embedded mode (jobs in threads of the API), on SQLite and PostgreSQL."""

from __future__ import annotations

import time
from collections.abc import Iterator
from typing import Any

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run
from service.settings import Settings
from tests.service import toy_agent
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"


@pytest.fixture
def client(db_url: str) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None))) as c:
        yield c


def _training(client: TestClient) -> dict[str, Any]:
    """A training that holds the machine for a while (0.01 s per step) and has progress to report."""
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 3000, "seed": 0, "verify_episodes": 0,
                                          "params": {"step_delay_s": 0.01}})
    assert r.status_code == 202, r.text
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        run: dict[str, Any] = client.get(f"{API}/runs/{r.json()['id']}").json()
        if run["status"] == "running" and run["progress"].get("steps", 0) > 0:
            return run
        time.sleep(0.05)
    raise AssertionError(f"the training did not start: {run}")


def test_correct_on_a_busy_machine_is_409_naming_the_run_unless_queued(client: TestClient) -> None:
    train = _training(client)
    r = client.post(f"{API}/machines/fermi-sim/correct", json={"optimizer": "cobyla", "max_steps": 5})
    assert r.status_code == 409, r.text
    detail = r.json()["detail"]
    assert f"run {train['id']} (train quadfit, running, " in detail and "/3000 steps) holds it" in detail, detail
    assert "queue=true" in detail
    assert client.get(f"{API}/runs", params={"kind": "correct"}).json()["total"] == 0  # nothing was created
    machine = next(m for m in client.get(f"{API}/machines").json() if m["name"] == "fermi-sim")
    assert machine["busy"] and machine["running_run"] == train["id"]
    assert machine["busy_with"].startswith(f"run {train['id']} (train quadfit, running")

    queued = client.post(f"{API}/machines/fermi-sim/correct", params={"queue": "true"},
                         json={"optimizer": "cobyla", "max_steps": 5, "seed": 1})
    assert queued.status_code == 202, queued.text
    run = queued.json()["run"]
    assert run["status"] in ("queued", "running") and run["queued_behind"]["id"] == train["id"], run
    assert run["queued_behind"]["text"].startswith(f"queued behind run {train['id']} (train quadfit, running")
    time.sleep(0.3)  # a worker thread has claimed it by now and waits for the machine: still behind the training
    polled = client.get(f"{API}/runs/{run['id']}").json()
    assert polled["status"] in ("queued", "running") and polled["progress"].get("machine_steps") is None, polled
    assert polled["queued_behind"]["id"] == train["id"], polled
    assert client.get(f"{API}/runs/{train['id']}").json()["queued_behind"] is None  # the holder waits for nothing
    listed = client.get(f"{API}/runs", params={"kind": "correct"}).json()["items"][0]
    assert listed["queued_behind"]["id"] == train["id"]

    assert client.post(f"{API}/runs/{train['id']}/cancel").status_code == 202
    done = wait_run(client, run["id"])
    assert done["status"] in ("succeeded", "not_reached") and done["queued_behind"] is None, done
    assert wait_run(client, train["id"])["queued_behind"] is None  # a running or ended run waits for nothing


def test_an_earlier_queued_run_makes_the_machine_busy(client: TestClient, db_url: str) -> None:
    """A run committed as queued (no worker has it yet) is ahead of any new correction: 409 says it is queued."""
    with make_sessionmaker(make_engine(db_url))() as session:
        waiting = Run(kind="correct", machine="fermi-sim", algorithm="cobyla", budget=5)
        session.add(waiting)
        session.commit()
        waiting_id = waiting.id
    r = client.post(f"{API}/machines/fermi-sim/correct", json={"max_steps": 5})
    assert r.status_code == 409, r.text
    assert f"run {waiting_id} (correct cobyla, queued, not started) is queued for it" in r.json()["detail"]
    queued = client.post(f"{API}/machines/fermi-sim/correct", params={"queue": "true"}, json={"max_steps": 5})
    assert queued.status_code == 202 and queued.json()["run"]["queued_behind"]["id"] == waiting_id, queued.text
    for run_id in (waiting_id, queued.json()["run"]["id"]):
        assert client.post(f"{API}/runs/{run_id}/cancel").status_code == 202
    # the second one's ticket may have started the first, the machine's next in line, and a 5-step correction
    # may end before its cancel: each ends, and nothing holds the machine after them
    for run_id in (waiting_id, queued.json()["run"]["id"]):
        assert wait_run(client, run_id)["status"] in ("cancelled", "succeeded", "not_reached")
    assert not next(m for m in client.get(f"{API}/machines").json() if m["name"] == "fermi-sim")["busy"]
