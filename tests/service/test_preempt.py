"""Pre-emption: `correct?preempt=true` on a machine that a training holds pauses the training at its next
step, runs the correction, and the training resumes from where the correction left the machine, its
episode cut there; it never learns from the correction's steps. Embedded mode on SQLite."""

from __future__ import annotations

import io
import itertools
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run
from service.settings import Settings
from tests.databases import migrated_sqlite
from tests.service import toy_agent
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"


@pytest.fixture
def url(tmp_path: Path) -> str:
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    return url


@pytest.fixture
def client(url: str) -> Iterator[TestClient]:
    # poll_cache_s 0: these tests watch a training's pause, which can last less than the 0.25 s for which a
    # process shares its polled answers (a change made by the executor, not by this API, shows up that late)
    with TestClient(create_app(Settings(database_url=url, redis_url=None, poll_cache_s=0))) as c:
        yield c


def _all(client: TestClient, path: str) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = []
    while True:
        page = client.get(f"{API}{path}", params={"limit": 1000, "offset": len(items)}).json()
        items += page["items"]
        if len(items) >= page["total"]:
            return items


def _train_and_preempt(client: TestClient, budget: int = 300, max_steps: int = 60) -> tuple[int, int]:
    """A training that has made 25 steps, and a correction that pre-empts it (its run id)."""
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": budget, "seed": 0, "verify_episodes": 0,
                                          "params": {"step_delay_s": 0.01}})
    train = r.json()["id"]
    deadline = time.monotonic() + 30
    while client.get(f"{API}/runs/{train}").json()["progress"].get("machine_steps", 0) < 25:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"preempt": "true"},
                    json={"optimizer": "cobyla", "max_steps": max_steps, "seed": 1})
    assert r.status_code == 202, r.text
    return train, r.json()["run"]["id"]



@pytest.mark.slow
def test_a_correction_preempts_a_training_which_resumes_without_learning_from_it(client: TestClient) -> None:
    train, correction_id = _train_and_preempt(client, max_steps=40)
    correction = client.get(f"{API}/runs/{correction_id}").json()
    assert correction["options"]["preempts"] == train
    again = client.post(f"{API}/machines/fermi-sim/correct", params={"preempt": "true"}, json={"max_steps": 5})
    assert again.status_code == 409 and f"run {correction['id']} pre-empts run {train}" in again.json()["detail"]
    seen = set()
    while (status := client.get(f"{API}/runs/{correction['id']}").json()["status"]) not in (
            "succeeded", "not_reached", "failed"):
        seen.add(client.get(f"{API}/runs/{train}").json()["status"])
        time.sleep(0.02)
    assert status in ("succeeded", "not_reached") and "paused" in seen, (status, seen)
    done = wait_run(client, train)
    assert done["status"] == "succeeded" and done["progress"]["preemptions"] == 1, done
    # a training that was pre-empted does not put the machine back at its start at its end
    assert done["metrics"]["safety"]["run"]["left_with"] == "stay: another run had the machine during this one"

    # the machine's writes: the training's, then the correction's (all of them, together), then the training's
    writes = [e for e in _all(client, "/audit") if e["event"] == "write"]
    order = [run for run, _ in itertools.groupby(e["run_id"] for e in writes)]
    assert order == [train, correction["id"], train], order
    # the training's episode ended at the pause (truncated), and the next one started where the correction left it
    steps = _all(client, f"/runs/{train}/transitions")
    assert len(steps) == 300
    cut = [i for i, t in enumerate(steps) if t["truncated"] and t["step"] < 9]  # horizon 10: a cut before its end
    assert len(cut) == 1, [(t["step"], t["truncated"]) for t in steps]
    corrected = _all(client, f"/runs/{correction['id']}/transitions")
    last_write = [e for e in writes if e["run_id"] == correction["id"]][-1]["new_raw"]
    last_index = max(i for i, e in enumerate(writes) if e["run_id"] == correction["id"])
    np.testing.assert_allclose(writes[last_index + 1]["old_raw"], last_write, atol=0.5)  # resumed from there
    # the policy learned only from the training's own steps (quadfit keeps every state it learned from)
    weights = client.get(f"{API}/policies/{done['result_policy_id']}/weights").content
    with np.load(io.BytesIO(weights), allow_pickle=False) as z:
        learned = z["states"]
    own = np.array([t["next_obs"] for t in steps])
    assert len(learned) == len(own) and np.allclose(learned, own, atol=1e-6)
    handed_over = own[cut[0]]  # where the training paused: a correction may evaluate that setting as well
    foreign = [t["next_obs"] for t in corrected if not np.allclose(t["next_obs"], handed_over, atol=1e-6)]
    assert len(foreign) >= len(corrected) - 2 and foreign
    for state in foreign:
        assert not np.any(np.all(np.isclose(learned, state, atol=1e-9), axis=1))


def test_only_a_training_that_holds_the_machine_is_preempted(client: TestClient, url: str) -> None:
    with make_sessionmaker(make_engine(url))() as session:
        waiting = Run(kind="verify", machine="fermi-sim", algorithm="quadfit", budget=5)
        session.add(waiting)
        session.commit()
        waiting_id = waiting.id
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"preempt": "true"}, json={"max_steps": 5})
    assert r.status_code == 409, r.text
    assert f"run {waiting_id} (verify quadfit, queued" in r.json()["detail"]
    assert "only a training that holds the machine can be pre-empted" in r.json()["detail"]
    assert client.post(f"{API}/runs/{waiting_id}/cancel").status_code == 202
    # an idle machine: preempt has nothing to pause, the correction just runs
    idle = client.post(f"{API}/machines/fermi-sim/correct", params={"preempt": "true", "wait": 30},
                       json={"optimizer": "cobyla", "max_steps": 5, "seed": 2})
    assert idle.status_code == 200 and "preempts" not in idle.json()["run"]["options"], idle.text


def _writes(client: TestClient) -> list[dict[str, Any]]:
    return [e for e in _all(client, "/audit") if e["event"] == "write"]


def test_a_training_cancelled_while_paused_ends_at_once_and_never_undoes_the_correction(client: TestClient) -> None:
    train, correction = _train_and_preempt(client)
    deadline = time.monotonic() + 30
    while client.get(f"{API}/runs/{train}").json()["status"] != "paused":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert client.post(f"{API}/runs/{train}/cancel").status_code == 202
    cancelled = wait_run(client, train)
    done = wait_run(client, correction)
    assert cancelled["status"] == "cancelled", cancelled
    assert done["status"] in ("succeeded", "not_reached"), done
    # it ended while paused: it never took the machine back (to restore its own start over the correction's
    # result), whichever of the two finished first (a short correction can end within the training's poll)
    assert cancelled["progress"]["preempted_by"] == correction, cancelled["progress"]
    assert "preemptions" not in cancelled["progress"], cancelled["progress"]
    writes = _writes(client)
    order = [run for run, _ in itertools.groupby(e["run_id"] for e in writes)]
    assert order == [train, correction], order
    steps = _all(client, f"/runs/{train}/transitions")
    assert steps[-1]["truncated"], steps[-1]  # its last episode ends where it handed over


def test_a_training_cancelled_after_a_preemption_returns_to_the_correction_result_not_its_own_start(
        client: TestClient) -> None:
    moved = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3})
    assert moved.status_code == 200, moved.text
    train, correction = _train_and_preempt(client)
    done = wait_run(client, correction)
    assert done["status"] in ("succeeded", "not_reached"), done
    deadline = time.monotonic() + 30
    while (run := client.get(f"{API}/runs/{train}").json())["progress"].get("preemptions") != 1 or run[
            "progress"].get("machine_steps", 0) < 40:
        assert run["status"] in ("running", "paused") and time.monotonic() < deadline, run
        time.sleep(0.02)
    assert client.post(f"{API}/runs/{train}/cancel").status_code == 202
    assert wait_run(client, train)["status"] == "cancelled"
    writes = _writes(client)
    start = writes[0]["old_raw"]  # where the training found the machine (the injected setting)
    corrected = [e for e in writes if e["run_id"] == correction][-1]["new_raw"]
    assert writes[-1]["run_id"] == train
    np.testing.assert_allclose(writes[-1]["new_raw"], corrected, atol=0.5)  # the restore: the correction's result
    assert np.max(np.abs(np.subtract(corrected, start))) > 100  # ... which is not the training's own start
