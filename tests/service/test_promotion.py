"""Guarded promotion: only a verified policy (20 confirmed verification episodes on its machine since its
training ended) becomes the active one, unless the admin says force; every promotion is audited.
Schedule and key changes are audited too. Embedded mode; the promotions on SQLite (they train and
verify: the rule does not depend on the backend), the audit columns of migration 0006 on both."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select

from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Episode, Run, RunStatus
from service.settings import Settings
from tests.databases import migrated_sqlite
from tests.service import toy_agent
from tests.service.test_api import wait_run

toy_agent.register()
API = "/api/v1"


@pytest.fixture
def sqlite_url(tmp_path: Path) -> str:
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    return url


@pytest.fixture
def client(sqlite_url: str) -> Iterator[TestClient]:
    with TestClient(create_app(Settings(database_url=sqlite_url, redis_url=None))) as c:
        yield c


def _policy(client: TestClient) -> dict[str, Any]:
    """A trained policy; its training's own closing verification (5 episodes) does not verify it."""
    r = client.post(f"{API}/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                          "budget": 100, "seed": 0, "verify_episodes": 5})
    train = wait_run(client, r.json()["id"])
    assert train["status"] == "succeeded", train
    policy: dict[str, Any] = client.get(f"{API}/policies/{train['result_policy_id']}").json()
    return policy


def _verify(client: TestClient, policy: int, episodes: int) -> dict[str, Any]:
    r = client.post(f"{API}/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": policy,
                                          "budget": episodes})
    done = wait_run(client, r.json()["id"])
    assert done["status"] == "succeeded", done
    return done


def _promote(client: TestClient, policy: int, **extra: Any) -> Any:
    return client.post(f"{API}/machines/fermi-sim/active-policy", json={"policy": policy, **extra})


@pytest.mark.slow
def test_only_a_verified_policy_is_promoted_without_force(client: TestClient) -> None:
    policy = _policy(client)
    assert policy["verification"] == {"verified": False, "confirmed": 0, "episodes": 0, "needed": 20,
                                      "success_rate": None, "run": None, "runs": [],
                                      "text": policy["verification"]["text"]}
    refused = _promote(client, policy["id"])
    assert refused.status_code == 409, refused.text
    assert "not verified: no verification on the machine since its training ended" in refused.json()["detail"]
    assert '"force": true' in refused.json()["detail"]

    first = _verify(client, policy["id"], 10)
    refused = _promote(client, policy["id"])
    assert refused.status_code == 409 and f"10 confirmed of 10 episodes in verification run {first['id']}" in \
        refused.json()["detail"]
    second = _verify(client, policy["id"], 10)  # the same 10 starts again: 20 confirmed, but never pooled
    refused = _promote(client, policy["id"])
    assert refused.status_code == 409 and "its best of 2 runs" in refused.json()["detail"], refused.text
    listed = client.get(f"{API}/policies/{policy['id']}").json()["verification"]
    assert (listed["confirmed"], listed["episodes"], listed["run"], listed["verified"]) == (10, 10, second["id"], False)
    third = _verify(client, policy["id"], 20)
    promoted = _promote(client, policy["id"])
    assert promoted.status_code == 200, promoted.text
    body = promoted.json()
    assert body["active"] and body["verification"]["verified"] and body["verification"]["confirmed"] == 20
    assert body["verification"]["run"] == third["id"]
    assert body["verification"]["runs"] == [first["id"], second["id"], third["id"]]

    # an unverified one: refused, then promoted with force, audited as forced
    other = _policy(client)
    assert _promote(client, other["id"]).status_code == 409
    machines = {m["name"]: m for m in client.get(f"{API}/machines").json()}
    assert machines["fermi-sim"]["active_policy"] == policy["id"]  # nothing changed
    forced = _promote(client, other["id"], force=True)
    assert forced.status_code == 200 and forced.json()["active"], forced.text
    events = client.get(f"{API}/audit", params={"event": "promote"}).json()["items"]
    assert [(e["event"], e["details"]["policy"], e["details"]["previous"], e["machine"]) for e in events] == [
        ("promote", policy["id"], None, "fermi-sim"), ("promote:forced", other["id"], policy["id"], "fermi-sim")]
    assert events[0]["details"]["confirmed"] == 20 and events[1]["details"]["verified"] is False
    assert events[0]["old_raw"] is None and events[0]["api_key_name"] == "anonymous"
    assert client.get(f"{API}/audit", params={"event": "promote:forced"}).json()["total"] == 1
    writes = client.get(f"{API}/audit", params={"event": "write"}).json()["items"]
    assert writes and all(w["event"] == "write" and w["old_raw"] is not None for w in writes)


def test_verifications_before_the_training_ended_do_not_count(client: TestClient, sqlite_url: str) -> None:
    """25 confirmed episodes of a verification that started before the policy's training ended (as if
    run on a checkpoint while it trained): still not verified."""
    policy = _policy(client)
    with make_sessionmaker(make_engine(sqlite_url))() as session:
        train = session.get_one(Run, policy["run_id"])
        early = Run(kind="verify", machine="fermi-sim", algorithm="quadfit", budget=25, policy_id=policy["id"],
                    status=RunStatus.SUCCEEDED, started_at=train.started_at, finished_at=train.finished_at)
        session.add(early)
        session.flush()
        session.add_all([Episode(run_id=early.id, index=i, length=1, success=True) for i in range(25)])
        session.commit()
        assert len(session.scalars(select(Episode.id).where(Episode.run_id == early.id)).all()) == 25
    assert not client.get(f"{API}/policies/{policy['id']}").json()["verification"]["verified"]
    assert _promote(client, policy["id"]).status_code == 409


def test_schedule_and_key_changes_are_audited(db_url: str) -> None:
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None))) as client:
        schedule = client.post(f"{API}/schedules", json={"name": "nightly", "machine": "fermi-sim", "cron": "0 2 * * *",
                                                         "algorithm": "quadfit", "budget": 40}).json()
        assert client.delete(f"{API}/schedules/{schedule['id']}").status_code == 204
        assert client.post(f"{API}/keys", json={"name": "night-shift", "role": "operator"}).status_code == 201
        assert client.delete(f"{API}/keys/night-shift").status_code == 200
        assert client.delete(f"{API}/keys/night-shift").status_code == 200  # again: nothing changes, no row
        events = client.get(f"{API}/audit").json()["items"]
        assert [(e["event"], e["machine"], e["api_key_name"]) for e in events] == [
            ("schedule:create", "fermi-sim", "anonymous"), ("schedule:delete", "fermi-sim", "anonymous"),
            ("key:create", None, "anonymous"), ("key:revoke", None, "anonymous")]
        assert events[0]["details"]["schedule"] == schedule["id"] and events[0]["details"]["cron"] == "0 2 * * *"
        assert events[2]["details"] == {"key": "night-shift", "role": "operator"}
        assert client.get(f"{API}/audit", params={"event": "key"}).json()["total"] == 2
