"""One state per simulated machine (service.machine_state) on SQLite and PostgreSQL: every opener sees the
same machine, a write's state commits with its audit row, a refused write still uses its fault up, and
faults are injected explicitly, audited, through the API."""

from __future__ import annotations

import json
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select, update

from machine_interface.config import get_machine_config
from machine_interface.errors import WriteRejected
from machine_interface.fermi_sim import REFERENCE
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, MachineStateRow, Run
from service.fencing import SqlWriteGuard, claim_machine
from service.machine_state import FaultRequest, inject_fault, make_shared_env, open_shared_machine
from service.settings import Settings
from tests.control_systems import toml_file

API = "/api/v1"


def test_every_opener_sees_one_machine_and_seeding_does_not_move_it(db_url: str) -> None:
    engine = make_engine(db_url)
    config = get_machine_config("fermi-sim")
    first, second = open_shared_machine(config, engine), open_shared_machine(config, engine)
    np.testing.assert_array_equal(first.read_actuators(), REFERENCE)
    first.move_to(REFERENCE + 1200)  # three ramped writes by one opener ...
    np.testing.assert_array_equal(second.read_actuators(), REFERENCE + 1200)  # ... seen by the other
    assert second.read_objective().value == pytest.approx(first.inner.true_intensity())
    env = make_shared_env(config, engine)
    env.machine.reseed(7)  # what env.reset(seed=...) does first: random streams only, no teleport
    np.testing.assert_array_equal(env.machine.read_actuators(), REFERENCE + 1200)
    with make_sessionmaker(engine)() as s:
        row = s.get_one(MachineStateRow, "fermi-sim")
        assert row.backend == "fermi_sim" and row.version >= 6 and row.state is not None


def test_a_guarded_write_commits_state_and_audit_together_and_a_refused_one_uses_its_fault_up(db_url: str) -> None:
    engine = make_engine(db_url)
    with make_sessionmaker(engine)() as s:
        run = Run(kind="train", machine="fermi-sim", algorithm="x", status="running")
        s.add(run)
        s.commit()
    token = claim_machine(engine, "fermi-sim", run.id, "test")
    assert token is not None
    machine = open_shared_machine(get_machine_config("fermi-sim"), engine)
    machine.write_guard = SqlWriteGuard(engine, "fermi-sim", run.id, token, "tester", lambda: None)
    machine.write_actuators(REFERENCE + 300)
    with make_sessionmaker(engine)() as s:
        audit = s.scalars(select(AuditEvent)).all()
    assert len(audit) == 1 and audit[0].new_raw == (REFERENCE + 300).tolist()
    assert open_shared_machine(get_machine_config("fermi-sim"), engine).inner.setting.tolist() == audit[0].new_raw
    machine.inner._do(lambda: machine.inner.inner.inject_write_rejections(1))  # one injected refusal
    with pytest.raises(WriteRejected):
        machine.write_actuators(REFERENCE + 600)
    machine.write_actuators(REFERENCE + 600)  # the refusal was used up although its transaction rolled back
    other = open_shared_machine(get_machine_config("fermi-sim"), engine)
    np.testing.assert_array_equal(other.read_actuators(), REFERENCE + 600)
    with make_sessionmaker(engine)() as s:
        assert [a.new_raw for a in s.scalars(select(AuditEvent).order_by(AuditEvent.id))] == [
            (REFERENCE + 300).tolist(), (REFERENCE + 600).tolist()]  # no audit row for the refused write


def test_faults_are_explicit_audited_and_refused_where_they_make_no_sense(db_url: str, tmp_path: Path) -> None:
    machines = toml_file(tmp_path / "machines.toml", [
        {"name": "fermi-sim", "backend": "fermi_sim"},
        {"name": "fermi-epics", "backend": "epics", "actuators": [{"setpoint": f"X:{i}"} for i in range(4)],
         "objective": {"pv": "X:I0"}},
    ])
    settings = Settings(database_url=db_url, redis_url=None, machines=str(machines))
    with TestClient(create_app(settings)) as client:
        r = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "state": [0.1, 0.9, 0.2, 0.8]})
        assert r.status_code == 200, r.text
        state = client.get(f"{API}/machines/fermi-sim/state").json()
        assert state["state"] == pytest.approx([0.1, 0.9, 0.2, 0.8], abs=1e-3) and state["intensity"] < 0.5
        assert state["raw_actuators"] == r.json()["new_raw"]
        beam = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "beam_loss", "events": 3})
        assert beam.status_code == 200 and beam.json()["events"] == 3
        off = client.get(f"{API}/machines/fermi-sim/state").json()  # the beam is off now: no reading, no 500
        assert off["intensity"] is None and not off["beam_available"] and off["raw_actuators"] == state["raw_actuators"]
        audit = client.get(f"{API}/audit", params={"machine": "fermi-sim"}).json()["items"]
        assert [(a["event"], a["run_id"]) for a in audit] == [("fault:setting", None), ("fault:beam_loss", None)]
        real = client.post(f"{API}/machines/fermi-epics/faults", json={"kind": "setting", "seed": 1})
        assert real.status_code == 409 and "not simulated" in real.json()["detail"]
        bad = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "state": [2, 0, 0, 0]})
        assert bad.status_code == 422
        assert client.post(f"{API}/machines/nowhere/faults", json={"kind": "beam_loss"}).status_code == 404
    with make_sessionmaker(make_engine(db_url))() as s:
        s.add(Run(kind="train", machine="fermi-sim", algorithm="naf2", status="running"))
        s.commit()
    with pytest.raises(ValueError, match="not simulated"):
        inject_fault(make_engine(db_url), get_machine_config("fermi-epics", machines), FaultRequest(kind="setting"),
                     "x")
    with TestClient(create_app(settings)) as client:
        busy = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "seed": 2})
        assert busy.status_code == 409 and "busy" in busy.json()["detail"]  # a move from outside mid-run: no


def test_a_stale_read_back_is_the_writers_own_and_a_reseed_keeps_the_command(db_url: str) -> None:
    """Stale read-backs are a reading taken too soon after one's own write: another opener (an API process,
    the next run) reads the settled setting; and seeding a shared machine leaves the safety layer's last
    command alone (it used to forget it, and a stale read-back then looked like a move from outside)."""
    from machine_interface.config import FermiSimConfig
    from machine_interface.fermi_sim import FermiSimOptions

    engine = make_engine(db_url)
    config = FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(lag=0.9, lag_persistence=0.9, seed=0))
    writer = open_shared_machine(config, engine)
    for k in range(1, 20):
        writer.write_actuators(REFERENCE + 100 * k)
        if writer.inner.inner._readback_stale:
            break
    assert writer.inner.inner._readback_stale, "no stale read-back in 19 writes at lag 0.9"
    setting = REFERENCE + 100 * k
    assert not np.allclose(writer.inner.read_actuators(), setting)  # the writer's own read-back lags ...
    np.testing.assert_array_equal(open_shared_machine(config, engine).read_actuators(), setting)  # ... no one else's
    command = writer.current_command()
    writer.reseed(3)
    np.testing.assert_array_equal(writer.last_command, command)
    writer.move_to(setting + 400)  # anchored on the real command: no MovedFromOutside
    np.testing.assert_array_equal(open_shared_machine(config, engine).read_actuators(), setting + 400)


def _row(engine: Any) -> tuple[int, str | None, Any]:
    with make_sessionmaker(engine)() as s:
        row = s.get_one(MachineStateRow, "fermi-sim")
        return row.version, row.state, row.updated_at


def test_a_state_get_writes_nothing_and_a_look_is_not_time_passing(db_url: str) -> None:
    """A look is one SELECT: the row (version, snapshot, random stream, fault counters) is the same after any
    number of GETs. Before, each GET was three locking write transactions, and its availability poll
    counted a beam loss down as a run's poll does."""
    engine = make_engine(db_url)
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None))) as client:
        moved = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "state": [0.2, 0.7, 0.4, 0.6]})
        assert moved.status_code == 200, moved.text
        client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "beam_loss", "events": 2})
        before = _row(engine)
        for _ in range(5):
            off = client.get(f"{API}/machines/fermi-sim/state").json()
            assert off["intensity"] is None and off["raw_actuators"] == moved.json()["new_raw"]
        assert _row(engine) == before  # nothing written: no version bump, the same snapshot and noise stream
        assert json.loads(before[1])["_beam_lost_for"] == 2


def test_a_state_get_does_not_wait_for_a_held_writer_nor_use_a_runs_fault(db_url: str) -> None:
    """A GET answers while another transaction holds the row's write lock (a run's step between its machine
    write and its commit); and a read timeout injected for a run's next read is neither the viewer's
    error nor used up by it."""
    engine = make_engine(db_url)
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None))) as client:
        moved = client.post(f"{API}/machines/fermi-sim/faults", json={"kind": "setting", "state": [0.3, 0.6, 0.5, 0.4]})
        with engine.connect() as writer:  # another transaction holds the row, as a run's step does
            writer.execute(update(MachineStateRow).where(MachineStateRow.machine == "fermi-sim")
                           .values(version=MachineStateRow.version + 1))
            with ThreadPoolExecutor(1) as pool:
                answer = pool.submit(client.get, f"{API}/machines/fermi-sim/state")
                try:
                    got = answer.result(timeout=5)
                finally:
                    writer.rollback()  # let an old-style GET through, so the test ends either way
        assert got.status_code == 200 and got.json()["raw_actuators"] == moved.json()["new_raw"]

        shared = open_shared_machine(get_machine_config("fermi-sim"), engine).inner
        shared._do(lambda: shared.inner.inject_read_timeouts(1))  # a fault aimed at a run's next read
        for _ in range(3):
            assert client.get(f"{API}/machines/fermi-sim/state").status_code == 200
        assert json.loads(_row(engine)[1])["_forced_timeouts"] == 1


def test_a_look_draws_its_own_noise_and_leaves_a_seeded_run_as_it_was(db_url: str, tmp_path: Path) -> None:
    """An opener reseeded to the same seed reads the same noisy values whatever the viewers looked at between
    its reads; and the looks are noisy themselves (independent draws), not a replay of the run's next reading."""
    machines = toml_file(tmp_path / "machines.toml", [
        {"name": "fermi-sim", "backend": "fermi_sim", "sim": {"noise": 0.05, "seed": 0}}])
    config = get_machine_config("fermi-sim", machines)
    engine = make_engine(db_url)
    machine = open_shared_machine(config, engine)
    machine.reseed(5)
    quiet = [machine.read_objective().value for _ in range(3)]
    machine.reseed(5)
    # poll_cache_s=0: each GET is a look of its own (within poll_cache_s, one process's GETs share one look)
    with TestClient(create_app(Settings(database_url=db_url, redis_url=None, machines=str(machines),
                                        poll_cache_s=0))) as client:
        looks = [client.get(f"{API}/machines/fermi-sim/state").json()["intensity"] for _ in range(4)]
    watched = [machine.read_objective().value for _ in range(3)]
    assert watched == quiet  # the viewers' looks took nothing from the shared stream
    assert len(set(looks)) == 4 and watched[0] / config.reference_intensity not in looks


def test_concurrent_looks_do_not_queue_on_one_connection(db_url: str) -> None:
    """Looks of one process at once each get a connection of their own (service.machine_state.SqlStateStore.peek):
    before, one connection under a lock made concurrent state GETs wait for each other's round trip
    (the API bench's profile had the API's threads waiting on that lock)."""
    import threading
    import time

    from sqlalchemy import event

    from service import machine_state
    from service.machine_state import SqlStateStore

    engine = make_engine(db_url)
    store = SqlStateStore(engine, "fermi_sim")
    store.ensure("fermi-sim")
    peeks: list[float] = []

    @event.listens_for(engine, "before_cursor_execute")
    def slow(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        if "FROM machine_states" in statement:
            peeks.append(time.monotonic())
            time.sleep(0.3)  # a slow round trip

    start = threading.Barrier(4)

    def look() -> Any:
        start.wait()
        return store.peek("fermi-sim")

    t0 = time.monotonic()
    with ThreadPoolExecutor(4) as pool:
        list(pool.map(lambda _: look(), range(4)))
    elapsed = time.monotonic() - t0
    assert len(peeks) == 4 and max(peeks) - min(peeks) < 0.25, [p - t0 for p in peeks]  # all four at once
    assert elapsed < 0.9, elapsed  # one after the other: >= 1.2 s
    # more looks at once than the store has connections: they wait for one, none is opened beyond
    opened: list[object] = []
    event.listen(engine, "engine_connect", lambda conn: opened.append(conn))
    many = machine_state.PEEK_CONNECTIONS + 4
    start = threading.Barrier(many)
    with ThreadPoolExecutor(many) as pool:
        list(pool.map(lambda _: look(), range(many)))
    assert len(opened) == machine_state.PEEK_CONNECTIONS - 4, len(opened)  # 4 were open already
    assert len(store._peek_connections) == machine_state.PEEK_CONNECTIONS
    store.close()
    assert store._peek_connections == []
    engine.dispose()
