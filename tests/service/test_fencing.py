"""One writer per machine at the safety layer: fencing tokens on every write path, steps from any
start, read-backs that lag or that someone else moved. Real databases (SQLite and PostgreSQL);
the machine is the simulated FERMI, whose write counter is the machine side's own count."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from machine_interface.config import FermiSimConfig, make_env
from machine_interface.errors import FencedOut, LimitViolation, MovedFromOutside
from machine_interface.fermi_sim import REFERENCE
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Run
from service.fencing import SqlWriteGuard, claim_machine, current_holder

MACHINE = "fermi-sim"


def _guarded_env(db_url: str, lost: list[str | None] | None = None, **config: Any) -> tuple[Any, Any, int]:
    engine = make_engine(db_url)
    with make_sessionmaker(engine)() as session:
        run = Run(kind="train", machine=MACHINE, algorithm="quadfit", status="running")
        session.add(run)
        session.commit()
        run_id = run.id
    token = claim_machine(engine, MACHINE, run_id, "test")
    assert token is not None
    env = make_env(FermiSimConfig(name=MACHINE, **config))
    reason = lost if lost is not None else [None]
    env.machine.write_guard = SqlWriteGuard(engine, MACHINE, run_id, token, "tester", lambda: reason[0])
    return env, engine, run_id


def _audit_rows(engine: Any) -> int:
    with make_sessionmaker(engine)() as session:
        return int(session.scalar(select(func.count()).select_from(AuditEvent)) or 0)


def test_every_write_path_with_a_stale_token_makes_no_backend_write(db_url: str) -> None:
    env, engine, run_id = _guarded_env(db_url)
    machine, backend = env.machine, env.machine.inner
    with machine.run():
        env.reset(seed=0)
        env.step(env.action_space.high)
    assert backend.writes == _audit_rows(engine) > 0  # the guard writes the audit row of every write
    record = machine.begin_run()
    record.best_setting, record.best_intensity = REFERENCE + 1000, 2.0  # dial-in will want to go back there
    assert claim_machine(engine, MACHINE, run_id + 1, "someone else") is not None  # another run claims it
    writes, rows = backend.writes, _audit_rows(engine)
    paths = {
        "step": lambda: env.step(env.action_space.high),
        "ramp": lambda: machine.move_to(REFERENCE + 1500),
        "reset": lambda: env.reset(options={"state": [0.1, 0.9, 0.1, 0.9]}),
        "dial-in": lambda: machine.dial_in(),
        "write": lambda: machine.write_actuators(REFERENCE),
    }
    for name, path in paths.items():
        with pytest.raises(FencedOut, match="fenced out"):
            path()
        assert backend.writes == writes, name
    record.start_setting = REFERENCE.copy()  # somewhere to restore to
    run = machine.abort("cancelled", on_abort="restore_start")  # the restore passes the same guard
    assert run is not None and run.restore_error and "FencedOut" in run.restore_error and run.restored_to is None
    with pytest.raises(FencedOut), machine.run():  # inside a run: the refusal holds, no restoring move
        env.step(env.action_space.high)
    assert machine.run_record is not None and machine.run_record.aborted_with == "hold"
    assert backend.writes == writes and _audit_rows(engine) == rows
    assert current_holder(engine, MACHINE) == (2, run_id + 1)


def test_a_lost_lease_or_an_unreadable_token_refuses_the_write(db_url: str, tmp_path: Any) -> None:
    lost: list[str | None] = [None]
    env, _, _ = _guarded_env(db_url, lost)
    env.reset(seed=0)
    writes = env.machine.inner.writes
    lost[0] = "the machine lease could not be renewed (ConnectionError)"
    with pytest.raises(FencedOut, match="lease could not be renewed"):
        env.step(env.action_space.high)
    lost[0] = None
    guard = env.machine.write_guard
    guard.engine = make_engine("postgresql+psycopg://nobody@127.0.0.1:1/none")  # a database that is not there
    guard.close()
    with pytest.raises(FencedOut, match="cannot be read"):
        env.step(env.action_space.high)
    assert env.machine.inner.writes == writes


def test_a_start_outside_the_limits_is_ramped_in_by_max_steps_and_audited_as_it_was(db_url: str) -> None:
    """Issue case 5: reference 131500, limits [131400, 131600], max step 50, machine at 131072."""
    env, engine, _ = _guarded_env(db_url, reference=[131500.0] * 4, limits=[(131400.0, 131600.0)] * 4, max_step=50,
                                  half_range=100)
    machine = env.machine
    assert np.allclose(machine.current_command(), 131072)  # as it is, not clipped to the limits
    with machine.run() as record:
        assert record.start_outside_limits and np.allclose(record.start_setting, 131072)
        machine.write_actuators(np.full(4, 131500.0))
        run = machine.abort("test", on_abort="restore_start")
    assert run is not None and np.allclose(run.restored_to, 131400)  # never back outside the limits
    assert np.allclose(machine.inner.setting, 131400)
    with make_sessionmaker(engine)() as session:
        rows = session.scalars(select(AuditEvent).order_by(AuditEvent.id)).all()
    assert rows[0].old_raw == [131072.0] * 4  # the real old value, not the clipped one
    chain = [rows[0].old_raw] + [r.new_raw for r in rows]
    assert all(np.abs(np.subtract(b, a)).max() <= 50 + 1e-9 for a, b in itertools.pairwise(chain))
    assert len(rows) == 7 + 1 + 1  # 328 counts in 7 writes of <= 50, one step in, one back to the limit
    assert np.allclose(rows[6].new_raw, 131400) and np.allclose(rows[7].new_raw, 131450)


def test_a_start_outside_the_limits_is_refused_by_option() -> None:
    env = make_env(FermiSimConfig(name=MACHINE, reference=[131500.0] * 4, limits=[(131400.0, 131600.0)] * 4,
                                  max_step=50, half_range=100, outside_limits="refuse"))
    with pytest.raises(LimitViolation, match="refusing to start"), env.machine.run():
        pass
    assert env.machine.inner.writes == 0


def test_a_stale_read_back_does_not_allow_a_double_step() -> None:
    env = make_env(FermiSimConfig(name=MACHINE))
    machine, sim = env.machine, env.machine.inner
    machine.write_actuators(REFERENCE + 500)
    sim._readback_stale = True  # a fault injected by hand: the sim's lag draws it at random otherwise
    assert np.allclose(machine.read_actuators(), REFERENCE)  # the read-back still shows the old setting
    machine.write_actuators(REFERENCE + 1000)  # one more step from the command: two from the read-back
    assert np.all(sim.setting - REFERENCE <= 500 + machine.policy.readback_tolerance)


def test_a_move_from_outside_stops_the_run_before_its_next_write_and_restores_nothing() -> None:
    env = make_env(FermiSimConfig(name=MACHINE))
    machine, sim = env.machine, env.machine.inner
    env.reset(seed=1)
    with pytest.raises(MovedFromOutside, match="moved from outside"), machine.run():
        env.step(env.action_space.high)
        sim.write_actuators(REFERENCE + 2000)  # the operator's own panel moves the knobs
        writes = sim.writes
        env.step(env.action_space.high)
    assert sim.writes == writes  # stopped before the write, and no restore
    assert machine.run_record is not None and machine.run_record.aborted_with == "hold"
    assert "moved from outside" in (machine.run_record.reason or "")


def test_lagging_read_backs_are_not_taken_for_outside_moves() -> None:
    env = make_env(FermiSimConfig(name=MACHINE, sim={"lag": 0.5, "seed": 3}))
    env.reset(seed=3)
    stale = 0
    for _ in range(60):
        _, _, terminated, truncated, info = env.step(env.action_space.sample())
        stale += info["readback_stale"]
        if terminated or truncated:
            env.reset()
    assert stale > 10  # the lag was there, and no read-back of it stopped the run
