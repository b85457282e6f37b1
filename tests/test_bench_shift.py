"""`beamtune bench shift`: a short shift on the simulator in seconds, with the tests' toy agent.

The shift runner trains and corrects nothing itself: the runs exist in the strategy's store, made by the
service's creation paths (the API's "correct now", the scheduler), the schedule fired on the simulated
clock, and the same seed gives the same shift, with the same trips for every strategy."""

from __future__ import annotations

import datetime as dt
import statistics
from pathlib import Path
from typing import Any

import pytest
from sqlalchemy import func, select

from benchmarks import shift
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Run, RunStatus, Schedule, TransitionRow
from tests.service import toy_agent

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out

toy_agent.register()

SHORT = shift.ShiftConfig(env="sim", regime="none", hours=0.2, seed=3, algorithm="quadfit", initial_budget=40,
                          warm_budget=15, cold_budget=40, cron="*/6 * * * *", verify_episodes=20,
                          fault_every_s=120.0, tick_s=60.0, on_training="queue")
STABLE = ("fault", "due_h", "fault_seed", "status", "method", "setting", "success", "confirmed_true", "writes",
          "readings", "true_final_intensity")


def _rows(report: dict[str, Any], name: str) -> dict[str, Any]:
    return next(r for r in report["strategies"] if r["name"] == name)


def _sessions(workdir: Path, strategy: str) -> Any:
    return make_sessionmaker(make_engine(f"sqlite:///{workdir / strategy / f'{strategy}.db'}"))


def test_a_short_shift_runs_through_the_service_and_repeats_with_its_seed(tmp_path: Path) -> None:
    first = shift.run(SHORT, ("no-policy", "warm-retrain"), workdir=tmp_path / "a")
    again = shift.run(SHORT, ("no-policy", "warm-retrain"), workdir=tmp_path / "b")
    faults = shift.fault_schedule(SHORT)
    assert first["fault_schedule"] == again["fault_schedule"] and len(faults) >= 3
    for name in ("no-policy", "warm-retrain"):
        a, b = _rows(first, name), _rows(again, name)
        assert a["corrections"] == len(faults)  # every trip corrected, none lost at the shift's end
        assert [{k: c[k] for k in STABLE} for c in a["correction_rows"]] == [
            {k: c[k] for k in STABLE} for c in b["correction_rows"]]
        assert [(t["kind"], t["schedule"], t["real_steps"], t["status"]) for t in a["training_rows"]] == [
            (t["kind"], t["schedule"], t["real_steps"], t["status"]) for t in b["training_rows"]]
    # the same trips (times, settings) for both strategies
    none, warm = _rows(first, "no-policy"), _rows(first, "warm-retrain")
    assert [(c["fault"], c["setting"]) for c in none["correction_rows"]] == [
        (c["fault"], c["setting"]) for c in warm["correction_rows"]]
    assert {c["method"] for c in none["correction_rows"]} == {"peak-model"}  # the default optimiser
    assert warm["policy_corrections"] >= 1 and warm["retrainings"] >= 1

    # what the store holds: runs made by the service (the API's anonymous caller, the scheduler), the
    # schedule fired on the simulated clock, the trips audited
    with _sessions(tmp_path / "a", "warm-retrain")() as session:
        runs = session.scalars(select(Run).order_by(Run.id)).all()
        corrections = [r for r in runs if r.kind == "correct"]
        assert len(corrections) == warm["corrections"] and {r.created_by for r in corrections} == {"anonymous"}
        trains = [r for r in runs if r.kind == "train"]
        assert {r.created_by for r in trains} == {"schedule:initial", "schedule:retrain"}
        assert all(r.status == RunStatus.SUCCEEDED for r in trains)
        assert trains[0].options["warm_start"] == "none" and len(trains) >= 2  # the initial one, from scratch
        # a re-training starts from the store and the active policy's weights (the policy pinned when it fired)
        assert all(r.options["warm_start"] == "data+policy" and r.options["warm_start_policy"] for r in trains[1:])
        verifies = [r for r in runs if r.kind == "verify"]
        assert {r.options["pipeline"]["train_run"] for r in verifies} == {r.id for r in trains}
        retrain = session.scalars(select(Schedule).where(Schedule.name == "retrain")).one()
        assert retrain.options["warm_start"] == "data+policy"
        fired = retrain.last_fired_at.replace(tzinfo=dt.UTC)
        assert shift.T0 < fired <= shift.T0 + dt.timedelta(hours=SHORT.hours)  # simulated, not today's date
        trips = session.scalars(select(AuditEvent).where(AuditEvent.event == "fault:setting")).all()
        assert len(trips) == len(faults) and {e.api_key_name for e in trips} == {"shift:injector-trip"}
    decided = [t for t in warm["training_rows"] if t["kind"] == "train" and t.get("promotion")]
    assert decided and all("promoted" in t["promotion"] for t in decided)


def test_a_trip_during_a_training_pre_empts_it(tmp_path: Path) -> None:
    config = shift.ShiftConfig(**{**SHORT.__dict__, "on_training": "preempt", "fault_every_s": 25.0,
                                  "hours": 0.15, "cron": "*/4 * * * *"})
    report = shift.run(config, ("cold-retrain",), workdir=tmp_path)
    row = _rows(report, "cold-retrain")
    preempting = [c for c in row["correction_rows"] if c["preempted"]]
    assert preempting, "no trip landed on a training: make the trips denser"
    assert row["corrections"] == len(shift.fault_schedule(config))
    with _sessions(tmp_path, "cold-retrain")() as session:
        for c in preempting:
            correction, training = session.get_one(Run, c["run_id"]), session.get_one(Run, c["preempted"])
            assert correction.options["preempts"] == training.id
            assert training.status == RunStatus.SUCCEEDED and training.progress["preemptions"] >= 1


def test_policy_corrections_hand_over_to_the_optimiser_when_asked(tmp_path: Path) -> None:
    config = shift.ShiftConfig(**{**SHORT.__dict__, "hand_over_after": 1})
    report = shift.run(config, ("trained-once",), workdir=tmp_path)
    row = _rows(report, "trained-once")
    assert "--hand-over-after 1" in report["command"] and row["policy_corrections"] >= 1
    with _sessions(tmp_path, "trained-once")() as session:
        for c in row["correction_rows"]:
            run = session.get_one(Run, c["run_id"])
            assert run.options.get("hand_over_after") == (1 if c["method"] == "policy" else None)  # asked, not 10
            assert c["handed_over_after"] == run.metrics.get("handed_over_after")
    assert row["handed_over"] == sum(c["handed_over_after"] == 1 for c in row["correction_rows"]) >= 1
    # the halves of the shift split the corrections in order, so the drift's effect can be read off them
    first, second = row["halves"]
    assert first["corrections"] + second["corrections"] == row["corrections"] >= 2
    assert first["handed_over"] + second["handed_over"] == row["handed_over"]
    half = row["corrections"] // 2
    assert second["median_machine_time"] == statistics.median(c["machine_time"] for c in row["correction_rows"][half:])
    assert report["targets"]["trained_once_handed_over_halves"] == [first["handed_over"], second["handed_over"]]


def test_a_warm_re_training_forgets_all_but_the_latest_stored_transitions_when_asked(tmp_path: Path) -> None:
    config = shift.ShiftConfig(**{**SHORT.__dict__, "stored_data_last": 30})
    report = shift.run(config, ("warm-retrain",), workdir=tmp_path)
    assert "--stored-data-last 30" in report["command"]
    retrains = [t for t in _rows(report, "warm-retrain")["training_rows"]
                if t["kind"] == "train" and t["schedule"] == "retrain"]
    assert retrains and all(t["stored_transitions"] == 30 for t in retrains)  # the store holds more by then
    with _sessions(tmp_path, "warm-retrain")() as session:
        schedule = session.scalars(select(Schedule).where(Schedule.name == "retrain")).one()
        assert schedule.options["stored_data_last"] == 30
        assert session.scalar(select(func.count()).select_from(TransitionRow)) > 60


def test_longer_corrections_trigger_a_re_training_between_the_cron_times(tmp_path: Path) -> None:
    # a cron that never comes in the shift: every re-training is the trigger's
    config = shift.ShiftConfig(**{**SHORT.__dict__, "cron": "0 0 1 1 *", "trigger_corrections": 1,
                                  "trigger_machine_time": 1.0})
    report = shift.run(config, ("cold-retrain",), workdir=tmp_path)
    assert "--trigger-corrections 1 --trigger-machine-time 1" in report["command"]
    retrains = [t for t in _rows(report, "cold-retrain")["training_rows"]
                if t["kind"] == "train" and t["schedule"] == "retrain"]
    assert retrains and {t["fired_by"] for t in retrains} == {"trigger"}
    with _sessions(tmp_path, "cold-retrain")() as session:
        for t in retrains:
            why = session.get_one(Run, t["id"]).options["trigger"]
            assert why["median_machine_time"] > why["median_machine_time_above"] == 1.0


def test_the_settings_and_the_contract(tmp_path: Path) -> None:
    report = shift.run(SHORT.__class__(**{**SHORT.__dict__, "hours": 0.1}), ("no-policy",), workdir=tmp_path)
    row = report["strategies"][0]
    for key in ("name", "confirmed_true_success_rate", "median_machine_time", "training_real_steps", "corrections"):
        assert key in row
    for key in ("regime", "hours", "seed", "algorithm", "initial_budget", "warm_budget", "cold_budget", "cron"):
        assert key in report["settings"]
    assert row["wall_s"] > 0 and len(row["load_before"]) == 3
    shift.plot(report, tmp_path / "shift.png")
    assert (tmp_path / "shift.png").stat().st_size > 1000


def test_unknown_strategy_is_refused() -> None:
    with pytest.raises(ValueError, match="unknown strategy"):
        shift.ShiftRunner("sometimes", SHORT, Path("/nonexistent"))


def test_the_command_writes_the_contract(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from beamtune_cli import app

    path = tmp_path / "shift.json"
    result = CliRunner().invoke(app, ["bench", "shift", "--env", "sim", "--regime", "none", "--hours", "0.1",
                                      "--seed", "1", "--strategies", "no-policy", "--fault-every-min", "2",
                                      "--json", str(path)])
    assert result.exit_code == 0, result.output
    report = json.loads(path.read_text())
    assert [r["name"] for r in report["strategies"]] == ["no-policy"] and report["strategies"][0]["corrections"] >= 1
    assert path.with_suffix(".png").stat().st_size > 1000 and report["settings"]["seed"] == 1
    assert CliRunner().invoke(app, ["bench", "shift", "--strategies", "sometimes"]).exit_code == 2
