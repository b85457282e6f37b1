"""Outcomes in words: a finished run's summary says what happened (solved, budget used, verification
rate against its target, correction confirmed or not), with a tone the page colours by. Embedded mode."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.settings import Settings
from tests.databases import migrated_sqlite
from tests.service import toy_agent
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"


@pytest.fixture
def client(tmp_path: Path) -> Iterator[TestClient]:
    """SQLite: the words do not depend on the backend (test_busy covers both), and it is the fastest."""
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    with TestClient(create_app(Settings(database_url=url, redis_url=None))) as c:
        yield c


def _train(client: TestClient, **body: object) -> dict[str, object]:
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "seed": 0, **body})
    assert r.status_code == 202, r.text
    return wait_run(client, r.json()["id"])


@pytest.mark.slow
def test_outcomes_say_what_happened(client: TestClient) -> None:
    unverified = _train(client, budget=60, verify_episodes=0)
    assert unverified["status"] == "succeeded"
    assert (unverified["outcome"], unverified["outcome_tone"]) == ("budget used (60 steps), not verified", "neutral")

    solved = _train(client, budget=100, verify_episodes=5)
    assert solved["status"] == "succeeded", solved
    assert (solved["outcome"], solved["outcome_tone"]) == (
        "solved at 100 steps (verification 1.00 of target 1.00)", "good")

    missed = _train(client, budget=100, verify_episodes=5, params={"target_offset": 0.3})
    rate = missed["metrics"]["verification"]["success_rate"]  # type: ignore[index]
    assert missed["status"] == "not_reached" and rate < 1.0, missed
    assert (missed["outcome"], missed["outcome_tone"]) == (
        f"budget used (100 steps), best verification {rate:.2f} of target 1.00", "warn")

    r = client.post(f"{API}/runs", json={"kind": "verify", "machine": "fermi-sim", "budget": 5,
                                          "policy": missed["result_policy_id"], "target_success_rate": 0.9})
    verify = wait_run(client, r.json()["id"])
    rate = verify["metrics"]["success_rate"]
    assert verify["status"] == "not_reached" and rate < 0.9, verify
    assert (verify["outcome"], verify["outcome_tone"]) == (f"verification success {rate:.2f} of target 0.90", "warn")

    # a correction from a detuned setting: one step does not reach the target, enough steps do (confirmed)
    assert client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3}).status_code == 200
    short = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                        json={"optimizer": "cobyla", "max_steps": 1, "seed": 1}).json()
    assert short["run"]["status"] == "not_reached", short
    assert (short["run"]["outcome"], short["run"]["outcome_tone"]) == ("did not reach it after 1 steps", "warn")
    full = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                       json={"optimizer": "cobyla", "max_steps": 80, "seed": 1}).json()
    assert full["run"]["status"] == "succeeded", full
    assert full["run"]["outcome_tone"] == "good"
    assert full["run"]["outcome"].startswith("reached the target (confirmed by ")
    assert full["run"]["outcome"].endswith(f" after {full['steps']} steps")

    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 5000, "params": {"step_delay_s": 0.01}})
    assert client.post(f"{API}/runs/{r.json()['id']}/cancel").status_code == 202
    cancelled = wait_run(client, r.json()["id"])
    assert (cancelled["outcome"], cancelled["outcome_tone"]) == ("cancelled", "neutral")
    running = client.get(f"{API}/runs", params={"status": "running"}).json()["items"]
    assert all(run["outcome"] is None for run in running)
