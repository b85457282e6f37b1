"""The REST API in embedded mode (no Redis: jobs in threads of the API process), over SQLite and PostgreSQL."""

from __future__ import annotations

import io
import pickle
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.api.app import create_app
from service.db.migrate import DatabaseBehind
from service.db.models import FINISHED_STATUSES
from service.settings import Settings
from service.store import from_npz
from tests.service import toy_agent
from tests.service.test_store import FERMI

toy_agent.register()
API = "/api/v1"


@pytest.fixture
def client(db_url: str) -> TestClient:
    app = create_app(Settings(database_url=db_url, redis_url=None))
    with TestClient(app) as c:
        yield c  # type: ignore[misc]


def wait_run(client: TestClient, run_id: int, timeout: float = 60) -> dict[str, Any]:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = client.get(f"{API}/runs/{run_id}").json()
        if run["status"] in FINISHED_STATUSES:
            return run
        time.sleep(0.05)
    raise AssertionError(f"run {run_id} did not finish: {run}")


def test_refuses_database_behind(tmp_path: Path) -> None:
    with pytest.raises(DatabaseBehind, match="beamtune db upgrade"):
        create_app(Settings(database_url=f"sqlite:///{tmp_path / 'new.db'}"))


@pytest.mark.slow
def test_train_verify_promote_correct_embedded(client: TestClient) -> None:
    health = client.get("/health").json()
    assert health["database"]["ok"] and health["redis"]["mode"] == "embedded"
    assert "fermi-sim" in [m["name"] for m in client.get(f"{API}/machines").json()]
    state = client.get(f"{API}/machines/fermi-sim/state").json()
    assert len(state["raw_actuators"]) == 4 and 0 <= state["intensity"] <= 1.5
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 100, "seed": 0, "verify_episodes": 0})
    assert r.status_code == 202, r.text
    train = wait_run(client, r.json()["id"])
    assert train["status"] == "succeeded" and train["progress"]["steps"] == 100, train
    policy = train["result_policy_id"]
    tr = client.get(f"{API}/runs/{train['id']}/transitions", params={"limit": 7, "offset": 50}).json()
    assert tr["total"] == 100 and len(tr["items"]) == 7 and len(tr["items"][0]["raw_actuators"]) == 4
    csv_text = client.get(f"{API}/runs/{train['id']}/transitions", params={"format": "csv"}).text
    assert len(csv_text.strip().splitlines()) == 101
    assert client.get(f"{API}/runs/{train['id']}/episodes").json()["total"] >= 1
    r = client.post(f"{API}/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": policy, "budget": 20})
    verify = wait_run(client, r.json()["id"])
    assert verify["metrics"]["success_rate"] == 1.0 and verify["status"] == "succeeded"
    assert client.get(f"{API}/policies/{policy}").json()["metrics"]["verification"]["success_rate"] == 1.0
    assert client.post(f"{API}/machines/fermi-sim/active-policy", json={"policy": policy}).json()["active"]
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60}, json={"max_steps": 20, "seed": 5})
    assert r.status_code == 200, r.text
    body = r.json()
    assert body["success"] and body["final_intensity"] > 0.95 and body["run"]["algorithm"] == "policy"
    assert body["run"]["options"]["hand_over_after"] == 10  # the default hand-over of a policy's correction
    stored = client.get(f"{API}/runs/{body['run']['id']}/transitions").json()["total"]
    assert stored == body["steps"]
    runs = client.get(f"{API}/runs", params={"kind": "train", "limit": 1}).json()
    assert runs["total"] == 1 and runs["items"][0]["id"] == train["id"]
    # a policy that has not confirmed a success after one step (a clipped step from an injector trip's setting)
    # hands over to the default optimiser, which finishes; every step of both is recorded
    assert client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 3}).status_code == 200
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                    json={"max_steps": 60, "seed": 5, "hand_over_after": 1})
    body = r.json()
    assert r.status_code == 200 and body["success"], r.text
    run = client.get(f"{API}/runs/{body['run']['id']}").json()
    assert run["options"]["hand_over_after"] == 1 and run["metrics"]["handed_over_after"] == 1, run["metrics"]
    assert run["metrics"]["method"] == "policy+peak-model" and body["steps"] > 1
    assert client.get(f"{API}/runs/{run['id']}/transitions").json()["total"] == body["steps"]
    # 0: the policy for all of its steps
    assert client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 4}).status_code == 200
    r = client.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                    json={"max_steps": 3, "seed": 5, "hand_over_after": 0})
    run = client.get(f"{API}/runs/{r.json()['run']['id']}").json()
    assert run["options"]["hand_over_after"] == 0 and run["metrics"]["handed_over_after"] is None, run["metrics"]
    assert run["metrics"]["method"] == "policy"
    r = client.post(f"{API}/machines/fermi-sim/correct", json={"optimizer": "cobyla", "hand_over_after": 5})
    assert r.status_code == 422 and "applies to a policy's correction; this one uses cobyla" in r.json()["detail"]


@pytest.mark.parametrize(
    ("body", "field"),
    [
        ({"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "params": {"explore_scale": 7}},
         ["body", "params", "explore_scale"]),
        ({"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "params": {"nope": 1}},
         ["body", "params", "nope"]),
        ({"kind": "train", "machine": "fermi-sim", "algorithm": "no-such"}, ["body", "algorithm"]),
        ({"kind": "train", "machine": "nowhere", "algorithm": "quadfit"}, ["body", "machine"]),
        ({"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "budget": 0}, ["body", "budget"]),
        ({"kind": "verify", "machine": "fermi-sim"}, ["body", "policy"]),
        ({"kind": "correct", "machine": "fermi-sim", "algorithm": "simplex"}, ["body", "algorithm"]),
        ({"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "dataset": 999}, ["body", "dataset"]),
    ],
)
def test_bad_run_requests_are_422_naming_the_field(client: TestClient, body: dict[str, Any], field: list[str]) -> None:
    r = client.post(f"{API}/runs", json=body)
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"] == field


def test_errors_are_json_4xx(client: TestClient) -> None:
    assert client.get(f"{API}/runs/12345").status_code == 404
    assert client.get(f"{API}/runs/abc").status_code == 422
    assert client.get(f"{API}/runs", params={"status": "bogus"}).status_code == 422
    assert client.post(f"{API}/runs/12345/cancel").status_code == 404
    assert client.get(f"{API}/machines/nowhere/state").status_code == 404
    assert client.post(f"{API}/machines/fermi-sim/active-policy", json={"policy": 99}).status_code == 422
    bad_json = client.post(f"{API}/runs", content=b"{not json", headers={"content-type": "application/json"})
    assert bad_json.status_code == 422
    assert client.post(f"{API}/schedules", json={"name": "x", "machine": "fermi-sim", "cron": "every day",
                                                 "algorithm": "quadfit", "budget": 5}).status_code == 422
    evil = pickle.dumps({"obs1": np.zeros(3), "x": _Boom()})
    r = client.post(f"{API}/datasets", files={"file": ("evil.pkl", evil)})
    assert r.status_code == 422 and "refusing" in r.json()["detail"]
    assert client.post(f"{API}/datasets", files={"file": ("x.txt", b"hello")}).status_code == 422


class _Boom:
    def __reduce__(self):  # type: ignore[no-untyped-def]
        return (exec, ("raise SystemExit('executed')",))


def test_dataset_upload_offline_train_export(client: TestClient) -> None:
    r = client.post(f"{API}/datasets", files={"file": (FERMI.name, FERMI.read_bytes())},
                    data={"name": "fermi2020", "machine": "fermi-sim"})
    assert r.status_code == 201, r.text
    dataset = r.json()
    assert dataset["n_transitions"] == 938
    assert client.post(f"{API}/datasets", files={"file": (FERMI.name, FERMI.read_bytes())},
                       data={"name": "fermi2020"}).status_code == 409
    exported = from_npz(client.get(f"{API}/datasets/{dataset['id']}/export").content)
    with open(FERMI, "rb") as f:
        original = pickle.load(f)  # the trusted shared file
    np.testing.assert_array_equal(exported.obs, original["obs1"])
    np.testing.assert_array_equal(exported.rewards, original["rews"])
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 5, "dataset": dataset["id"]})
    run = wait_run(client, r.json()["id"])
    # offline: nothing touched, and nothing on the machine has tried the policy
    assert run["status"] == "not_verified" and run["outcome_tone"] == "warn", run
    assert run["outcome"] == (f"budget used (5 updates on dataset {dataset['id']}), not verified on the machine: "
                              "verify the policy before promoting it")
    assert client.get(f"{API}/runs/{run['id']}/transitions").json()["total"] == 0
    csv_bytes = client.get(f"{API}/datasets/{dataset['id']}/export", params={"format": "csv"}).content
    again = client.post(f"{API}/datasets", files={"file": ("again.csv", io.BytesIO(csv_bytes))}).json()
    np.testing.assert_array_equal(
        from_npz(client.get(f"{API}/datasets/{again['id']}/export").content).next_obs, original["obs2"]
    )


def test_cancel_running_training(client: TestClient) -> None:
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 2000, "params": {"step_delay_s": 0.02}})
    run_id = r.json()["id"]
    deadline = time.monotonic() + 30
    while client.get(f"{API}/runs/{run_id}/transitions").json()["total"] < 5 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert client.post(f"{API}/runs/{run_id}/cancel").status_code == 202
    run = wait_run(client, run_id)
    assert run["status"] == "cancelled"
    kept = client.get(f"{API}/runs/{run_id}/transitions").json()["total"]
    assert 5 <= kept < 2000
    assert client.post(f"{API}/runs/{run_id}/cancel").status_code == 409
    # resume continues from the stored steps and finishes the budget
    r = client.post(f"{API}/runs/{run_id}/resume")
    assert r.status_code == 202
    client.post(f"{API}/runs/{run_id}/cancel")  # and can be stopped again
    assert wait_run(client, run_id)["status"] == "cancelled"


def test_correction_on_the_twin_reports_its_confirmation(client: TestClient) -> None:
    fault = client.post(f"{API}/machines/fermi-2020-twin/faults", json={"kind": "setting", "seed": 3})
    assert fault.status_code == 200, fault.text  # the twin drifted away: a correction starts where it is
    r = client.post(f"{API}/machines/fermi-2020-twin/correct", params={"wait": 60},
                    json={"max_steps": 100, "seed": 3, "optimizer": "peak-model"})
    assert r.status_code == 200, r.text
    body = r.json()
    # confirmed, and truly near the target: the rule's 99 % bound allows a false success in ~1 % of corrections
    # (measured by `bench corrections`, not by one draw, which moves with the noise stream's history: a full run
    # once confirmed this correction at a true 0.935)
    assert body["success"] and body["confirmed"] and body["true_final_intensity"] > 0.9
    readings = body["run"]["metrics"]["confirmation"]["readings"]
    assert body["summary"] == f"reached the target (confirmed by {readings} readings)" and readings >= 2
    assert body["readings"] > body["writes"] >= body["steps"] > 0
    assert body["run"]["metrics"]["safety"]["success_rule"].startswith("confirmed success")
    # it started where the fault left the twin (read back with the twin's read-back noise)
    start = body["run"]["metrics"]["safety"]["run"]["start_setting"]
    assert max(abs(a - b) for a, b in zip(start, fault.json()["new_raw"], strict=True)) < 20
