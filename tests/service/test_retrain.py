"""Re-training that keeps a drifting machine tuned: warm starts from the store and the active
policy, forgetting stale data, promotion by a paired comparison that noise cannot fake, and the trigger
that re-trains when corrections get longer. In-process jobs; the scheduler's pipelines on SQLite and
PostgreSQL (its row locks differ), the rest on SQLite."""

from __future__ import annotations

import datetime as dt
import re
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from agents.registry import load_agent
from machine_interface.config import get_machine_config
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Policy, Run, RunStatus, Schedule
from service.machine_state import FaultRequest, inject_fault
from service.promotion import paired_comparison
from service.runs import training as training_module
from service.runs.create import create_run
from service.runs.handlers import execute_run
from service.runs.requests import CorrectRun, RunCreate, RunSpecError, TrainRun, run_request
from service.scheduler import Scheduler, initial_due
from service.settings import Settings
from service.store import activate_policy, active_policy
from tests.databases import migrated_sqlite
from tests.service import toy_agent

toy_agent.register()
API = "/api/v1"
MACHINE = "fermi-sim"
PROBES = np.random.default_rng(3).uniform(0, 1, size=(8, 4)).astype(np.float32)


@pytest.fixture
def db(tmp_path: Path) -> str:
    url = migrated_sqlite(tmp_path / 'beamtune.db')
    return url


class InlineDispatcher:
    """Runs a run to its end inside `enqueue`: the scheduler's pipeline, deterministic and in one thread."""

    def __init__(self, settings: Settings) -> None:
        self.settings = settings

    def enqueue(self, run: Run) -> None:
        execute_run(run.id, self.settings.database_url, self.settings)

    def job_state(self, run: Run) -> str | None:
        return None


def _per_episode(confirmed: list[bool], machine_time: list[int]) -> dict[str, list[Any]]:
    return {"confirmed": confirmed, "machine_time": machine_time}


# -- the paired comparison -------------------------------------------------------------------------------
def test_an_identical_policy_is_not_better_than_itself() -> None:
    same = _per_episode([True] * 18 + [False] * 2, [9, 11, 13] * 6 + [30, 30])
    result = paired_comparison(same, same)
    assert not result["better"] and result["confirmed"]["p"] == 1.0 and result["machine_time"]["p"] == 1.0


def test_a_clearly_better_policy_is_better() -> None:
    incumbent = _per_episode([True] * 10 + [False] * 10, [12] * 10 + [30] * 10)
    more = _per_episode([True] * 20, [12] * 20)
    by_success = paired_comparison(more, incumbent)
    assert by_success["better"] and by_success["confirmed"]["candidate_only"] == 10
    assert by_success["confirmed"]["p"] < 0.025
    faster = paired_comparison(_per_episode([True] * 20, [6] * 20), _per_episode([True] * 20, [12] * 20))
    assert faster["better"] and faster["machine_time"]["p"] < 0.025 and faster["confirmed"]["p"] == 1.0
    # faster, but losing more successes than it wins: not better
    losing = paired_comparison(_per_episode([True] * 17 + [False] * 3, [6] * 20), _per_episode([True] * 20, [12] * 20))
    assert not losing["better"]


def test_noise_alone_does_not_promote() -> None:
    """Two identical policies on a noisy machine: each episode's success and machine time are noise around
    the same values. The rule may promote at most alpha of the time; comparing one verification's
    success rate, then its mean length (`better_or_equal`, no pairing) promotes about half the time."""
    def better_or_equal(new: dict[str, Any], old: dict[str, Any]) -> bool:
        if new["success_rate"] != old["success_rate"]:
            return bool(new["success_rate"] > old["success_rate"])
        return bool(new["mean_episode_length"] <= old["mean_episode_length"])

    rng = np.random.default_rng(0)
    promoted = old_rule = 0
    trials = 400
    for _ in range(trials):
        base = rng.integers(8, 20, size=20)  # the start's difficulty: the same for both (paired)
        runs = [(rng.random(20) < 0.9, base + rng.integers(-3, 4, size=20)) for _ in range(2)]
        (ok_a, t_a), (ok_b, t_b) = runs
        comparison = paired_comparison(_per_episode(list(ok_a), list(t_a)), _per_episode(list(ok_b), list(t_b)))
        promoted += comparison["better"]
        old_rule += better_or_equal({"success_rate": ok_a.mean(), "mean_episode_length": t_a.mean()},
                                    {"success_rate": ok_b.mean(), "mean_episode_length": t_b.mean()})
    assert promoted / trials <= 0.05
    assert old_rule / trials > 0.3


# -- warm starts ---------------------------------------------------------------------------------------------
def _train(sessions: sessionmaker[Session], db: str, *, budget: int, params: dict[str, Any] | None = None,
           seed: int = 0, algorithm: str = "quadfit", **kw: Any) -> Run:
    settings = Settings(database_url=db, redis_url=None)
    with sessions() as s:
        run = create_run(s, settings, TrainRun(machine=MACHINE, algorithm=algorithm, budget=budget,
                                               params=params or {}, seed=seed, verify_episodes=0, **kw))
        s.commit()
        run_id = run.id
    assert execute_run(run_id, db, settings) == "succeeded"
    with sessions() as s:
        return s.get_one(Run, run_id)


def test_warm_start_options_are_checked(db: str) -> None:
    sessions = make_sessionmaker(make_engine(db))
    settings = Settings(database_url=db, redis_url=None)
    with sessions() as s:
        for kwargs, field, words in [
            ({"warm_start": "policy"}, "warm_start", "one of 'none', 'data', 'data+policy'"),
            ({"warm_start": "data+policy"}, "warm_start", "no active policy"),
            ({"stored_data_last": 10}, "stored_data_last", "only a training from stored data"),
            ({"warm_start": "none", "stored_data_last": 10}, "stored_data_last", "only a training from stored data"),
        ]:
            with pytest.raises(RunSpecError, match=re.escape(words)) as info:
                body = {"kind": "train", "machine": MACHINE, "algorithm": "quadfit", **kwargs}
                create_run(s, settings, run_request(body))
            assert info.value.loc == ("body", field)
        with pytest.raises(RunSpecError, match="only a training"):
            RunCreate(kind="correct", machine=MACHINE, warm_start="data").request()
        with pytest.raises(RunSpecError, match="either a policy or an optimiser"):
            create_run(s, settings, CorrectRun(machine=MACHINE, algorithm="cobyla", policy=1))
    app = create_app(Settings(database_url=db, redis_url=None))
    with TestClient(app) as client:
        bad = client.post(f"{API}/runs", json={"kind": "train", "machine": MACHINE, "algorithm": "quadfit",
                                               "warm_start": "weights"})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "warm_start"]
        bad = client.post(f"{API}/runs", json={"kind": "train", "machine": MACHINE, "algorithm": "quadfit",
                                               "warm_start": "data+policy"})
        assert bad.status_code == 422 and "no active policy" in bad.text
        base = {"name": "s", "machine": MACHINE, "cron": "0 2 * * *", "algorithm": "quadfit", "budget": 10}
        bad = client.post(f"{API}/schedules", json={**base, "warm_start": "everything"})
        assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "warm_start"]
        bad = client.post(f"{API}/schedules", json={**base, "trigger_corrections": 5})
        assert bad.status_code == 422 and "together" in bad.text
        ok = client.post(f"{API}/schedules", json={**base, "warm_start": "data+policy", "stored_data_last": 300,
                                                   "trigger_corrections": 5, "trigger_machine_time": 20, "seed": 3})
        assert ok.status_code == 201, ok.text
        assert ok.json()["options"] == {"verify_episodes": 20, "warm_start": "data+policy", "promotion_alpha": 0.05,
                                        "stored_data_last": 300, "seed": 3,
                                        "trigger": {"corrections": 5, "median_machine_time_above": 20.0}}
        plain = client.post(f"{API}/schedules", json={**base, "name": "plain"}).json()
        assert plain["options"] == {"verify_episodes": 20, "warm_start": "data", "promotion_alpha": 0.05}


def test_a_warm_start_begins_with_the_active_policys_weights_and_the_stored_data(
        db: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """NAF2 (its data does not move its weights until it learns): the re-train's first predictions are the
    active policy's exactly; from scratch they are not. The policy's own buffer is replaced by the store's
    selection, so `stored_data_last` bounds what it learns from."""
    sessions = make_sessionmaker(make_engine(db))
    small = {"hidden_sizes": [16, 16], "gradient_steps": 1, "batch_size": 8, "warmup_steps": 5}
    first = _train(sessions, db, budget=30, params=small, algorithm="naf2")
    with sessions() as s:
        policy = s.get_one(Policy, first.result_policy_id)
        activate_policy(s, policy)
        s.commit()
        expected = load_agent("naf2", policy.weights).predict(PROBES)[0]

    seen: dict[str, Any] = {}
    original = training_module.train_on_machine

    def spy(job: Any, run: Run, agent: Any, env: Any, steps_done: int) -> dict[str, Any]:
        seen[run.options.get("warm_start")] = (agent.predict(PROBES)[0], len(agent.buffer))
        return original(job, run, agent, env, steps_done)

    monkeypatch.setattr(training_module, "train_on_machine", spy)
    warm = _train(sessions, db, budget=3, params=small, algorithm="naf2", warm_start="data+policy",
                  stored_data_last=12)
    cold = _train(sessions, db, budget=3, params=small, algorithm="naf2", seed=1, warm_start="none")
    data = _train(sessions, db, budget=3, params=small, algorithm="naf2", seed=2, warm_start="data")
    predictions, buffered = seen["data+policy"]
    np.testing.assert_array_equal(predictions, expected)
    assert buffered == 12  # the policy's 30 own transitions forgotten; the store's last 12 in their place
    assert warm.options["warm_start_policy"] == first.result_policy_id
    assert warm.progress["warm_start"] == "data+policy" and warm.progress["stored_transitions"] == 12
    assert not np.allclose(seen["none"][0], expected) and seen["none"][1] == 0
    assert cold.progress["warm_start"] == "none" and cold.progress["stored_transitions"] == 0
    # 'data': fresh weights on everything stored so far (30 + 3 + 3 real steps)
    assert not np.allclose(seen["data"][0], expected) and seen["data"][1] == data.progress["stored_transitions"] == 36


# -- the scheduler: warm starts, paired promotion, the trigger --------------------------------------------
def _scheduler(db: str) -> tuple[Scheduler, sessionmaker[Session]]:
    settings = Settings(database_url=db, redis_url=None)
    sessions = make_sessionmaker(make_engine(db))
    return Scheduler(sessions, InlineDispatcher(settings), settings), sessions


def _schedule(sessions: sessionmaker[Session], **options: Any) -> Schedule:
    with sessions() as s:
        schedule = Schedule(name="shift", machine=MACHINE, cron="0 * * * *", algorithm="quadfit", budget=60,
                            params={}, options={"verify_episodes": 20, "seed": 0, **options},
                            next_due_at=initial_due("0 * * * *"))
        s.add(schedule)
        s.commit()
        s.refresh(schedule)
        return schedule


def _drive(scheduler: Scheduler, now: dt.datetime) -> dict[str, Any]:
    """Tick until the pipeline decides: three ticks when every claim goes through; a run whose claim met a
    database that did not answer in time stays queued until the tick's reconciler runs it (after 5 s)."""
    fired = scheduler.tick(now)["fired"]
    assert len(fired) == 1
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        decided = scheduler.tick(now)["decided"]
        if decided:
            with scheduler.sessions() as s:
                promotion: dict[str, Any] = s.get_one(Run, decided[0]).metrics["promotion"]
                return promotion
        time.sleep(0.5)
    with scheduler.sessions() as s:
        left = s.execute(select(Run.id, Run.kind, Run.status).order_by(Run.id)).all()
    raise AssertionError(f"the pipeline did not decide: {left}")


@pytest.mark.slow
def test_schedule_warm_starts_and_promotes_only_a_policy_shown_better(db_url: str) -> None:
    db = db_url
    scheduler, sessions = _scheduler(db)
    # the machine at its reference, whatever an earlier test left in this process (audited, like any move)
    inject_fault(make_engine(db), get_machine_config(MACHINE, None), FaultRequest(kind="setting", state=[0.5] * 4),
                 "test")
    # the incumbent: a policy trained on too little data (5 steps) to find the optimum, made active by hand
    bad = _train(sessions, db, budget=5)
    with sessions() as s:
        activate_policy(s, s.get_one(Policy, bad.result_policy_id))
        s.commit()
    schedule = _schedule(sessions, warm_start="data+policy", stored_data_last=200)
    due = schedule.next_due_at.replace(tzinfo=dt.UTC) if schedule.next_due_at else None
    assert due is not None
    # 1. the warm start pins the active policy; with the stored data and fresh steps it learns past it
    first = _drive(scheduler, due)
    assert first["promoted"], first
    assert first["comparison"]["rule"] == "paired" and first["comparison"]["confirmed"]["p"] < 0.025
    assert set(first["verification_runs"]) == {"candidate", "incumbent"}  # verified: then the incumbent
    assert first["comparison"]["pairs"] == 20
    with sessions() as s:
        train = s.get_one(Run, s.get_one(Policy, first["policy_id"]).run_id)
        assert train.options["warm_start"] == "data+policy"
        assert train.options["warm_start_policy"] == bad.result_policy_id
        assert train.options["stored_data_last"] == 200 and train.progress["stored_transitions"] == 5
        assert active_policy(s, MACHINE).id == first["policy_id"]  # type: ignore[union-attr]
    # 2. the next re-train is as good as the now-active policy: equal is not better, nothing changes
    second = _drive(scheduler, due + dt.timedelta(hours=1))
    assert not second["promoted"] and not second["comparison"]["better"], second
    assert "not shown better" in second["reason"]
    with sessions() as s:
        assert active_policy(s, MACHINE).id == first["policy_id"]  # type: ignore[union-attr]
        assert s.get_one(Run, s.get_one(Policy, second["policy_id"]).run_id).options["warm_start_policy"] == \
            first["policy_id"]


def test_data_policy_without_an_active_policy_starts_from_the_data(db: str) -> None:
    scheduler, sessions = _scheduler(db)
    schedule = _schedule(sessions, warm_start="data+policy")
    assert schedule.next_due_at is not None
    decision = _drive(scheduler, schedule.next_due_at.replace(tzinfo=dt.UTC))
    assert decision["promoted"] and decision["comparison"] is None  # no incumbent: verified is enough
    with sessions() as s:
        train = s.get_one(Run, s.get_one(Policy, decision["policy_id"]).run_id)
        assert train.options["warm_start"] == "data" and "no active policy" in train.options["warm_start_fallback"]


@pytest.mark.slow
def test_corrections_that_get_longer_trigger_a_retrain(db_url: str) -> None:
    scheduler, sessions = _scheduler(db_url)
    schedule = _schedule(sessions, trigger={"corrections": 3, "median_machine_time_above": 20})
    now = dt.datetime(2026, 1, 1, 0, 30, tzinfo=dt.UTC)
    with sessions() as s:
        s.get_one(Schedule, schedule.id).next_due_at = now + dt.timedelta(days=1)  # the cron is not due
        s.commit()

    def corrections(*times: int) -> None:
        with sessions() as s:
            for t in times:
                s.add(Run(kind="correct", machine=MACHINE, algorithm="policy", budget=100, status=RunStatus.SUCCEEDED,
                          metrics={"writes": t // 2, "readings": t - t // 2, "success": True}))
            s.commit()

    corrections(10, 10)
    assert scheduler.tick(now)["fired"] == []  # two corrections of the three it looks at
    corrections(30)
    assert scheduler.tick(now)["fired"] == []  # median of (30, 10, 10): 10
    corrections(40)
    fired = scheduler.tick(now)["fired"]
    assert len(fired) == 1
    with sessions() as s:
        run = s.get_one(Run, fired[0])
        assert run.options["trigger"]["median_machine_time"] == 30 and len(run.options["trigger"]["corrections"]) == 3
    for _ in range(3):
        scheduler.tick(now)  # the pipeline finishes; no correction since: nothing fires again
    assert scheduler.tick(now)["fired"] == []


def test_cli_train_sends_the_warm_start_and_refuses_an_unknown_one(monkeypatch: pytest.MonkeyPatch) -> None:
    from typer.testing import CliRunner

    from beamtune_cli.app import app
    from service.client import Client
    sent: list[dict[str, Any]] = []

    def fake(self: Client, method: str, path: str, **kwargs: Any) -> Any:
        sent.append(kwargs.get("json", {}))
        return {"id": 1, "kind": "train", "status": "queued", "metrics": {}, "algorithm": "quadfit", "progress": {}}

    monkeypatch.setattr(Client, "json", fake)
    runner = CliRunner()
    bad = runner.invoke(app, ["train", MACHINE, "--warm-start", "weights"])
    assert bad.exit_code == 2 and "--warm-start" in bad.output and not sent
    runner.invoke(app, ["train", MACHINE, "--warm-start", "data+policy", "--stored-data-last", "500", "--json"])
    assert sent[-1]["warm_start"] == "data+policy" and sent[-1]["stored_data_last"] == 500
