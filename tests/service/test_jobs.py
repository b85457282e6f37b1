"""Job code in embedded mode (threads, no Redis) on both databases: train, verify, correct, cancel."""

from __future__ import annotations

import pytest
from sqlalchemy import func, insert, select

from machine_interface.config import get_machine_config
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Policy, Run, TransitionRow
from service.machine_state import FaultRequest, inject_fault
from service.runs.handlers import execute_run
from service.runs.lifecycle import reap_stale_runs
from service.store import activate_policy
from tests.service import toy_agent

toy_agent.register()


def _run(sessions, **values) -> int:  # type: ignore[no-untyped-def]
    with sessions() as s:
        run = Run(machine="fermi-sim", **values)
        s.add(run)
        s.commit()
        return run.id


@pytest.mark.slow
def test_train_verify_correct_in_process(db_url: str) -> None:
    sessions = make_sessionmaker(make_engine(db_url))
    train = _run(sessions, kind="train", algorithm="quadfit", budget=100, options={"seed": 0, "checkpoint_every": 40})
    status = execute_run(train, db_url)
    with sessions() as s:
        assert status == "succeeded", s.get_one(Run, train).error
    with sessions() as s:
        run = s.get_one(Run, train)
        assert run.progress["steps"] == 100 and run.result_policy_id
        # the closing verification on the machine decided the status; its steps are stored too
        verification = run.metrics["verification"]
        assert verification["n_episodes"] == 20 and verification["success_rate"] >= verification["target"] == 1.0
        verify_steps = s.scalar(select(func.count()).where(TransitionRow.run_id == train)) - 100
        assert 0 < verify_steps <= 20 * 10
        assert s.get_one(Policy, run.result_policy_id).metrics["verification"]["run_id"] == train
        kinds = s.scalars(select(Policy.kind).where(Policy.run_id == train).order_by(Policy.id)).all()
        assert kinds == ["checkpoint", "checkpoint", "final"]
        activate_policy(s, s.get_one(Policy, run.result_policy_id))
        s.commit()
    verify = _run(sessions, kind="verify", algorithm="quadfit", budget=10)
    assert execute_run(verify, db_url) == "succeeded"
    correct = _run(sessions, kind="correct", algorithm="policy", budget=20, options={"seed": 4})
    assert execute_run(correct, db_url) == "succeeded"
    with sessions() as s:
        assert s.get_one(Run, verify).metrics["success_rate"] == 1.0
        result = s.get_one(Run, correct).metrics
        assert result["success"] and result["final_intensity"] > 0.95
        steps = s.scalar(select(func.count()).where(TransitionRow.run_id == correct))
        assert steps == result["steps"]
        assert s.scalar(select(func.count()).select_from(AuditEvent).where(AuditEvent.run_id == correct)) >= steps


def test_clean_runs_that_miss_their_target_end_not_reached(db_url: str) -> None:
    """A run is `succeeded` only when it did what it was asked; a clean miss is `not_reached`."""
    sessions = make_sessionmaker(make_engine(db_url))
    # 5 steps of training cannot pass a 100 % closing verification; nor can 2 evaluations correct
    train = _run(sessions, kind="train", algorithm="quadfit", budget=5, options={"seed": 0, "verify_episodes": 5})
    assert execute_run(train, db_url) == "not_reached"
    with sessions() as s:  # the training put the machine back where it found it, after its verification's starts
        left = s.get_one(Run, train).metrics["safety"]["run"]
        assert left["left_with"] == "restore_start" and left["restored_to"] == left["start_setting"], left
    # the correction starts far from the target (a fault puts the machine there), where 2 evaluations cannot reach
    inject_fault(make_engine(db_url), get_machine_config("fermi-sim"),
                 FaultRequest(kind="setting", state=[0.1, 0.9, 0.1, 0.9]), "test")
    correct = _run(sessions, kind="correct", algorithm="cobyla", budget=2, options={"seed": 2})
    assert execute_run(correct, db_url) == "not_reached"
    with sessions() as s:
        run = s.get_one(Run, train)
        assert run.metrics["verification"]["success_rate"] < 1.0 and run.error is None and run.result_policy_id
        policy = s.get_one(Policy, run.result_policy_id)
        assert policy.kind == "final" and policy.metrics["verification"]["run_id"] == train
    verify = _run(sessions, kind="verify", algorithm="quadfit", budget=10, policy_id=run.result_policy_id,
                  options={"target_success_rate": 1.0})
    assert execute_run(verify, db_url) == "not_reached"
    with sessions() as s:
        assert s.get_one(Run, verify).metrics["target"] == 1.0
        assert not s.get_one(Run, correct).metrics["success"]


def test_the_light_clients_know_every_finished_state() -> None:
    """The HTTP client and the page keep their own copy of the finished states (the client must start
    without SQLAlchemy): both must match the one enum."""
    from pathlib import Path

    from service import client
    from service.db.models import FINISHED_STATUSES

    assert set(client.FINISHED) == set(FINISHED_STATUSES)
    page = (Path(client.__file__).parent / "web" / "static" / "app.js").read_text()
    assert all(f'"{status}"' in page.split("const FINISHED")[1].split(";")[0] for status in FINISHED_STATUSES)


def test_optimizer_correction_and_bad_algorithm_fail_cleanly(db_url: str) -> None:
    sessions = make_sessionmaker(make_engine(db_url))
    ok = _run(sessions, kind="correct", algorithm="cobyla", budget=150, options={"seed": 2})
    bad = _run(sessions, kind="correct", algorithm="policy", budget=5)
    assert execute_run(ok, db_url) == "succeeded"
    assert execute_run(bad, db_url) == "failed"
    with sessions() as s:
        assert s.get_one(Run, ok).metrics["success"]
        assert "no active policy" in (s.get_one(Run, bad).error or "")


def test_reaper_fails_runs_without_heartbeat(db_url: str) -> None:
    import datetime as dt

    sessions = make_sessionmaker(make_engine(db_url))
    old = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=60)
    stale = _run(sessions, kind="train", algorithm="quadfit", status="running", heartbeat_at=old, worker="w1")
    fresh = _run(sessions, kind="train", algorithm="quadfit", status="running", heartbeat_at=dt.datetime.now(dt.UTC))
    assert reap_stale_runs(sessions, stale_after_s=10) == [stale]
    with sessions() as s:
        assert s.get_one(Run, stale).status == "failed" and "w1" in (s.get_one(Run, stale).error or "")
        assert s.get_one(Run, fresh).status == "running"


def test_reaper_fails_a_stale_run_whose_worker_froze_inside_a_transaction(pg_url: str) -> None:
    """A worker SIGSTOPped between inserting a row that references its run (an audit row, a transition)
    and the commit leaves PostgreSQL's foreign-key lock (FOR KEY SHARE) on the run row. The reaper's
    row lock must not conflict with it, or the frozen run stays 'running' for as long as the worker
    sleeps (seen in test_faults at load 4.5: the paused training was never reaped)."""
    import datetime as dt

    engine = make_engine(pg_url)
    sessions = make_sessionmaker(engine)
    old = dt.datetime.now(dt.UTC) - dt.timedelta(seconds=60)
    stale = _run(sessions, kind="train", algorithm="quadfit", status="running", heartbeat_at=old, worker="w1")
    frozen = engine.connect()
    transaction = frozen.begin()
    try:
        frozen.execute(insert(AuditEvent).values(time=old, machine="fermi-sim", run_id=stale, old_raw=[0.0] * 4,
                                                 new_raw=[1.0] * 4))
        assert stale in reap_stale_runs(sessions, stale_after_s=10)
        with sessions() as s:
            assert s.get_one(Run, stale).status == "failed"
    finally:
        transaction.rollback()
        frozen.close()
        engine.dispose()
