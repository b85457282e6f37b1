"""API keys and roles: 401 without a valid key, 403 for a weak role, hashes only, audit names the key."""

from __future__ import annotations

import hashlib
import json
import logging

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from typer.testing import CliRunner

from beamtune_cli.app import app as cli
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import ApiKey, AuditEvent
from service.settings import AuthSettings, Settings
from tests.databases import migrated_sqlite

API = "/api/v1"


def hdr(token: str) -> dict[str, str]:
    return {"X-API-Key": token}


def test_missing_unknown_and_bearer(api: TestClient, keys: dict[str, str]) -> None:
    assert api.get("/health").status_code == 200  # the one open endpoint
    r = api.get(f"{API}/runs")
    assert r.status_code == 401 and "API key is required" in r.json()["detail"]
    r = api.get(f"{API}/runs", headers=hdr("bt_not-a-key"))
    assert r.status_code == 401 and "unknown" in r.json()["detail"]
    assert api.get(f"{API}/runs", headers={"Authorization": f"Bearer {keys['viewer']}"}).status_code == 200
    assert api.get(f"{API}/runs", headers=hdr(keys["viewer"])).status_code == 200


def test_roles(api: TestClient, keys: dict[str, str]) -> None:
    body = {"kind": "correct", "machine": "fermi-sim", "algorithm": "cobyla", "budget": 3, "seed": 1}
    r = api.post(f"{API}/runs", json=body, headers=hdr(keys["viewer"]))
    assert r.status_code == 403 and "needs operator" in r.json()["detail"]
    r = api.post(f"{API}/runs", json=body, headers=hdr(keys["operator"]))
    assert r.status_code == 202, r.text
    r = api.post(f"{API}/machines/fermi-sim/active-policy", json={"policy": 1}, headers=hdr(keys["operator"]))
    assert r.status_code == 403 and "needs admin" in r.json()["detail"]
    r = api.post(f"{API}/machines/fermi-sim/active-policy", json={"policy": 999}, headers=hdr(keys["admin"]))
    assert r.status_code == 422  # admin gets through to validation
    assert api.get(f"{API}/keys", headers=hdr(keys["operator"])).status_code == 403
    sched = {"name": "n", "machine": "fermi-sim", "cron": "0 3 * * *", "algorithm": "naf2", "budget": 10}
    assert api.post(f"{API}/schedules", json=sched, headers=hdr(keys["operator"])).status_code == 403
    assert api.get(f"{API}/schedules", headers=hdr(keys["viewer"])).status_code == 200


def test_keys_over_http_and_revocation(api: TestClient, keys: dict[str, str]) -> None:
    r = api.post(f"{API}/keys", json={"name": "script", "role": "viewer"}, headers=hdr(keys["admin"]))
    assert r.status_code == 201, r.text
    token = r.json()["key"]
    listed = api.get(f"{API}/keys", headers=hdr(keys["admin"])).json()
    assert "script" in [k["name"] for k in listed] and all("key" not in k for k in listed)
    assert api.get(f"{API}/runs", headers=hdr(token)).status_code == 200
    assert api.delete(f"{API}/keys/script", headers=hdr(keys["admin"])).status_code == 200
    assert api.get(f"{API}/runs", headers=hdr(token)).status_code == 401
    assert api.post(f"{API}/keys", json={"name": "x", "role": "god"}, headers=hdr(keys["admin"])).status_code == 422


def test_audit_names_the_key(api: TestClient, keys: dict[str, str], sqlite_url: str) -> None:
    detune = {"kind": "setting", "seed": 3}  # the simulated machine drifts off (a fault, audited too)
    assert api.post(f"{API}/machines/fermi-sim/faults", json=detune, headers=hdr(keys["viewer"])).status_code == 403
    assert api.post(f"{API}/machines/fermi-sim/faults", json=detune, headers=hdr(keys["operator"])).status_code == 200
    r = api.post(f"{API}/machines/fermi-sim/correct", params={"wait": 60},
                 json={"optimizer": "cobyla", "max_steps": 5, "seed": 3}, headers=hdr(keys["operator"]))
    assert r.status_code == 200, r.text
    assert r.json()["run"]["created_by"] == "operator"
    with make_sessionmaker(make_engine(sqlite_url))() as session:
        machine = AuditEvent.machine.is_not(None)
        names = set(session.scalars(select(AuditEvent.api_key_name).where(machine)).all())
        events = set(session.scalars(select(AuditEvent.event).where(machine)).all())
        # the fixture's keys were made directly in the database (as `beamtune keys create` does): audited, by no key
        made = session.execute(select(AuditEvent.event, AuditEvent.api_key_name).where(AuditEvent.machine.is_(None)))
        assert sorted(made.all()) == [("key:create", None)] * 3
    assert names == {"operator"} and events == {"fault:setting", "write"}


def test_cli_keys_store_only_a_hash(sqlite_url: str, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("BEAMTUNE_DATABASE_URL", sqlite_url)
    runner = CliRunner()
    out = runner.invoke(cli, ["keys", "create", "alice", "--role", "operator", "--json"])
    assert out.exit_code == 0, out.output
    token = json.loads(out.stdout)["key"]
    with make_sessionmaker(make_engine(sqlite_url))() as session:
        row = session.scalars(select(ApiKey)).one()
    assert row.key_hash == hashlib.sha256(token.encode()).hexdigest() and token not in row.key_hash
    bad = runner.invoke(cli, ["keys", "create", "bob", "--role", "root"])
    assert bad.exit_code == 2 and "unknown role" in bad.output
    dup = runner.invoke(cli, ["keys", "create", "alice", "--role", "viewer"])
    assert dup.exit_code == 2 and "exists already" in dup.output
    listed = runner.invoke(cli, ["keys", "list", "--json"])
    assert [k["name"] for k in json.loads(listed.stdout)] == ["alice"]
    assert runner.invoke(cli, ["keys", "revoke", "alice"]).exit_code == 0
    assert json.loads(runner.invoke(cli, ["keys", "list", "--json"]).stdout)[0]["revoked_at"]
    assert runner.invoke(cli, ["keys", "revoke", "nobody"]).exit_code == 2


def test_auth_off_only_explicitly_with_warning(sqlite_url: str, caplog: pytest.LogCaptureFixture) -> None:
    with caplog.at_level(logging.WARNING, logger="beamtune.api"):
        app = create_app(Settings(database_url=sqlite_url, auth=AuthSettings(disabled=True)))
    assert "DISABLED" in caplog.text
    with TestClient(app) as client:
        assert client.get(f"{API}/runs").status_code == 200
    assert AuthSettings.model_fields["disabled"].default is False


def test_key_revoked_over_the_api_stops_working_at_once(tmp_path) -> None:
    from fastapi.testclient import TestClient

    from service.api.app import create_app
    from service.settings import Settings

    url = migrated_sqlite(tmp_path / 'k.db')
    settings = Settings(database_url=url)
    with TestClient(create_app(settings)) as client:
        from service import auth as auth_module

        state = client.app.state.beamtune
        with state.sessions() as session:
            _, admin = auth_module.create_key(session, "root", "admin")
            _, viewer = auth_module.create_key(session, "eve", "viewer")
            session.commit()
        assert client.get("/api/v1/runs", headers={"X-API-Key": viewer}).status_code == 200  # now cached
        assert client.delete("/api/v1/keys/eve", headers={"X-API-Key": admin}).status_code == 200
        assert client.get("/api/v1/runs", headers={"X-API-Key": viewer}).status_code == 401


def test_concurrent_requests_of_one_key_share_one_keys_table_read(sqlite_url: str, keys: dict[str, str]) -> None:
    """Requests of a key that is not (or no longer) cached wait for one read of it, not one read each:
    before, each took a thread for the same keys-table read (the API bench's profile: ~30 % of the API's
    busy thread time at 200 req/s, as the 2 s cache entries of the bench's keys expired)."""
    import asyncio
    import time

    import httpx
    from sqlalchemy import event

    app = create_app(Settings(database_url=sqlite_url, redis_url=None, auth=AuthSettings(disabled=False)))
    state = app.state.beamtune
    reads: list[str] = []

    @event.listens_for(state.engine, "before_cursor_execute")
    def slow_key_read(conn: object, cursor: object, statement: str, *args: object) -> None:
        if "FROM api_keys" in statement:
            reads.append(statement)
            time.sleep(0.3)  # a database that answers slowly: the window in which requests pile up

    async def burst() -> list[int]:
        async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:
            answers = await asyncio.gather(*(client.get(f"{API}/runs", headers=hdr(keys["viewer"]))
                                             for _ in range(8)))
        return [a.status_code for a in answers]

    assert asyncio.run(burst()) == [200] * 8
    assert len(reads) == 1, reads
    for digest, (principal, _) in list(state.key_cache.items()):
        state.key_cache[digest] = (principal, time.monotonic() - 1)  # expired
    assert asyncio.run(burst()) == [200] * 8
    assert len(reads) == 2, reads
    assert state.key_lookups == {}
    bad = asyncio.run(_unknown_key_burst(app))
    assert bad == [401] * 4 and len(reads) == 3


async def _unknown_key_burst(app: object) -> list[int]:
    import asyncio

    import httpx

    async with httpx.AsyncClient(transport=httpx.ASGITransport(app=app), base_url="http://test") as client:  # type: ignore[arg-type]
        answers = await asyncio.gather(*(client.get(f"{API}/runs", headers=hdr("bt_no-such-key"))
                                         for _ in range(4)))
    return [a.status_code for a in answers]
