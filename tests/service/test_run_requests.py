"""A run's request is typed per kind, its options are parsed in one place, and stored runs were converted.

The bodies POST /runs took before the typed requests are still taken (the same fields, the same
messages for a field a kind does not take); a stored run keeps every option with its value; the
migration 0007 turns the old free-form options into the typed shape on SQLite and PostgreSQL."""

from __future__ import annotations

import datetime as dt
import re
from pathlib import Path
from typing import Any

import pytest
import sqlalchemy as sa

from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.runs.create import create_run
from service.runs.requests import (
    CorrectRun,
    RunCreate,
    RunSpecError,
    TrainRun,
    VerifyRun,
    correct_options,
    run_request,
    train_options,
    verify_options,
)
from service.settings import Settings
from tests.service.conftest import runs_at_0007

REPO = Path(__file__).resolve().parents[2]
PARSER = REPO / "service" / "runs" / "requests.py"
MIGRATION = REPO / "migrations" / "versions" / "0007_typed_run_options.py"
# `x.options.get("seed")`, `x.options["seed"]`, `(x.options or {}).get("seed")`, `x["options"]["seed"]`,
# `x.get("options", {}).get("seed")`: one option read by its name from a run's (or schedule's) dict
STRING_KEYED = re.compile(
    r"""\boptions\)?\s*(?:or\s*\{\}\s*\)\s*)?(?:\.get\(\s*["']|\[\s*["'])"""
    r"""|\[\s*["']options["']\s*\]\s*(?:\.get\(|\[)"""
    r"""|\.get\(\s*["']options["'][^)]*\)\s*(?:or\s*\{\}\s*\)\s*)?(?:\.get\(|\[)""")


def _string_keyed_reads(text: str) -> list[str]:
    return [line.strip() for line in text.splitlines() if STRING_KEYED.search(line)]


def test_the_grep_sees_every_way_of_reading_one_option() -> None:
    for line in ['seed = run.options.get("seed")', 'x = run.options["preempts"]', "(run.options or {}).get('role')",
                 'run["options"]["target_success_rate"]', 'run.get("options", {}).get("target_success_rate")',
                 '(created.get("options") or {}).get("preempts")', 'schedule.options["trigger"]']:
        assert _string_keyed_reads(line) == [line], line
    for line in ["options = train_options(run)", "CorrectOptions.model_validate(created.get('options') or {})",
                 "env.reset(options={'state': start})", "options.seed"]:
        assert _string_keyed_reads(line) == [], line


def test_no_string_keyed_read_of_a_runs_options_outside_its_parser() -> None:
    found = {}
    for package in ("service", "benchmarks", "beamtune_cli"):
        for path in (REPO / package).rglob("*.py"):
            if path == PARSER:
                continue
            if reads := _string_keyed_reads(path.read_text()):
                found[str(path.relative_to(REPO))] = reads
    assert found == {}


@pytest.mark.parametrize("body, kind", [
    ({"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": 10, "params": {"gamma": 0.9},
      "seed": 1, "checkpoint_every": 5, "verify_episodes": 0, "target_success_rate": 0.9}, TrainRun),
    ({"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "warm_start": "data", "stored_data_last": 9},
     TrainRun),
    ({"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "dataset": 3, "policy": 2}, TrainRun),
    ({"kind": "verify", "machine": "fermi-sim", "policy": 2, "budget": 20, "seed": 4, "target_success_rate": 0.8,
      "params": {}, "algorithm": "naf2", "checkpoint_every": 10}, VerifyRun),
    ({"kind": "correct", "machine": "fermi-sim", "algorithm": "cobyla", "budget": 50, "seed": 2, "params": {},
      "checkpoint_every": 10}, CorrectRun),
    ({"kind": "correct", "machine": "fermi-sim", "policy": 2, "algorithm": "policy"}, CorrectRun),
])
def test_bodies_taken_before_are_taken_as_their_kinds_request(body: dict[str, Any], kind: type) -> None:
    request = RunCreate.model_validate(body).request()
    assert type(request) is kind and request.machine == "fermi-sim"


@pytest.mark.parametrize("body, field, words", [
    ({"kind": "correct", "verify_episodes": 3}, "verify_episodes", "only a training has a closing verification"),
    ({"kind": "correct", "target_success_rate": 0.5}, "target_success_rate", "the machine's threshold"),
    ({"kind": "verify", "dataset": 1}, "dataset", "only used by offline training"),
    ({"kind": "verify", "params": {"gamma": 0.9}}, "params", "verification takes no params"),
    ({"kind": "correct", "params": {"gamma": 0.9}}, "params", "corrections take no params"),
    ({"kind": "verify", "warm_start": "data"}, "warm_start", "only a training starts warm"),
    ({"kind": "train"}, "algorithm", "training needs an algorithm"),
    ({"kind": "train", "algorithm": "naf2", "warm_start": "weights"}, "warm_start", "one of 'none', 'data'"),
])
def test_a_field_the_kind_does_not_take_is_named(body: dict[str, Any], field: str, words: str) -> None:
    with pytest.raises(RunSpecError, match=re.escape(words)) as info:
        run_request({"machine": "fermi-sim", **body})
    assert info.value.loc == ("body", field)


def test_a_stored_run_keeps_every_option_with_its_value(db_url: str) -> None:
    settings = Settings(database_url=db_url, redis_url=None)
    with make_sessionmaker(make_engine(db_url))() as session:
        train = create_run(session, settings, TrainRun(machine="fermi-sim", algorithm="naf2", seed=3))
        correct = create_run(session, settings, CorrectRun(machine="fermi-sim", algorithm="cobyla"))
        session.commit()
        assert train.options == {"seed": 3, "checkpoint_every": 100, "verify_episodes": 20,
                                 "target_success_rate": 1.0}
        assert train_options(train).from_store is False and train.budget == 500
        assert correct.options == {} and correct_options(correct).hand_over_after is None
        with pytest.raises(TypeError, match="a correct run has no train options"):
            train_options(correct)


OLD_OPTIONS: list[tuple[str, dict[str, Any], dict[str, Any]]] = [
    ("train", {"seed": 1, "use_stored_data": True, "warm_start": "data+policy", "warm_start_policy": 4,
               "verify_episodes": 0, "trigger": {"corrections": [5, 6], "median_machine_time": 30.0,
                                                 "median_machine_time_above": 20.0}},
     {"seed": 1, "warm_start": "data+policy", "warm_start_policy": 4, "verify_episodes": 0, "checkpoint_every": 100,
      "target_success_rate": 1.0, "trigger": {"corrections": [5, 6], "median_machine_time": 30.0,
                                              "median_machine_time_above": 20.0}}),
    ("train", {"use_stored_data": True}, {"warm_start": "data", "checkpoint_every": 100, "verify_episodes": 20,
                                          "target_success_rate": 1.0}),
    ("train", {"checkpoint_every": 7}, {"checkpoint_every": 7, "verify_episodes": 20, "target_success_rate": 1.0}),
    ("verify", {"pipeline_train_run": 3, "role": "candidate", "stop_after_failures": 2, "checkpoint_every": 9},
     {"pipeline": {"train_run": 3, "role": "candidate"}, "stop_after_failures": 2, "target_success_rate": 1.0}),
    ("correct", {"hand_over_after": 10, "preempts": 2, "seed": 0, "checkpoint_every": 100},
     {"hand_over_after": 10, "preempts": 2, "seed": 0}),
]


def test_the_migration_types_the_stored_options_and_back(database_at_0006: str) -> None:
    url = database_at_0006
    migrate.upgrade(url, "0006")
    engine = make_engine(url)
    runs = runs_at_0007()
    with engine.begin() as conn:
        for kind, old, _ in OLD_OPTIONS:
            conn.execute(runs.insert().values(kind=kind, machine="fermi-sim", algorithm="x", status="succeeded",
                                              options=old, budget=1, params={}, progress={}, metrics={}, attempts=0,
                                              cancel_requested=False, created_at=dt.datetime.now(dt.UTC)))
    migrate.upgrade(url, "0007")
    with engine.connect() as conn:
        stored = [row.options for row in conn.execute(sa.select(runs.c.options).order_by(runs.c.id))]
    assert stored == [new for _, _, new in OLD_OPTIONS]
    # what the migration wrote is what the parsers read
    parse = {"train": train_options, "verify": verify_options, "correct": correct_options}
    for (kind, _, _), options in zip(OLD_OPTIONS, stored, strict=True):
        assert parse[kind](_Row(kind, options)).stored() == options
    from alembic import command

    command.downgrade(migrate.alembic_config(url), "0006")
    with engine.connect() as conn:
        back = [row.options for row in conn.execute(sa.select(runs.c.options).order_by(runs.c.id))]
    assert back[0]["use_stored_data"] is True and back[3]["pipeline_train_run"] == 3 and back[3]["role"] == "candidate"
    engine.dispose()


class _Row:
    def __init__(self, kind: str, options: dict[str, Any]) -> None:
        self.kind, self.options = kind, options


def test_the_migration_does_not_import_the_application() -> None:
    """A migration must do the same whatever the code becomes: it writes its conversion out."""
    assert not re.search(r"^\s*(from|import)\s+(service|agents|machine_interface)\b", MIGRATION.read_text(), re.M)
