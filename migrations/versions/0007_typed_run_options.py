"""typed run options: each kind's options in the shape service.runs.requests parses, defaults filled in

A run's options were a free dict written at several places. Now each kind has one typed model
(TrainOptions, VerifyOptions, CorrectOptions) and a run row keeps every option with its value, so
a stored run says what it ran with even after a default changes. This converts the rows:
- train: `use_stored_data` (true when the run started from the machine's store) becomes
  `warm_start` ("data" where none was given: what such a run did); `checkpoint_every` (100),
  `verify_episodes` (20) and `target_success_rate` (1.0) are filled in where missing;
- verify: `pipeline_train_run` and `role` (a schedule's pipeline) become `pipeline: {train_run, role}`;
  `target_success_rate` (1.0) is filled in where missing;
- every kind: keys the kind never read (e.g. `checkpoint_every` on a correction) are dropped.
The downgrade puts `use_stored_data` and the pipeline keys back; filled-in defaults stay (the old
code read the same values from them).

Revision ID: 0007
Revises: 0006
Create Date: 2026-12-25 12:30:00
"""
from collections.abc import Sequence
from typing import Any

import sqlalchemy as sa
from alembic import op

revision: str = '0007'
down_revision: str | None = '0006'
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

# The conversion is written out here, not imported: a migration must do the same thing whatever the
# application code becomes later.
KEPT = {
    "train": ("seed", "checkpoint_every", "verify_episodes", "target_success_rate", "warm_start",
              "warm_start_policy", "warm_start_fallback", "stored_data_last", "trigger"),
    "verify": ("seed", "target_success_rate", "stop_after_failures", "pipeline"),
    "correct": ("seed", "hand_over_after", "preempts"),
}
DEFAULTS: dict[str, dict[str, Any]] = {
    "train": {"checkpoint_every": 100, "verify_episodes": 20, "target_success_rate": 1.0},
    "verify": {"target_success_rate": 1.0},
}

runs = sa.table("runs", sa.column("id", sa.Integer), sa.column("kind", sa.String),
                sa.column("options", sa.JSON))


def typed(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    new = dict(options)
    if kind == "train":
        if new.pop("use_stored_data", False) and new.get("warm_start") is None:
            new["warm_start"] = "data"
    elif kind == "verify":
        train_run, role = new.pop("pipeline_train_run", None), new.pop("role", None)
        if train_run is not None and role is not None:
            new["pipeline"] = {"train_run": int(train_run), "role": role}
    new = {**DEFAULTS.get(kind, {}), **{k: v for k, v in new.items() if v is not None}}
    return {k: v for k, v in new.items() if k in KEPT.get(kind, ()) and v is not None}


def untyped(kind: str, options: dict[str, Any]) -> dict[str, Any]:
    old = dict(options)
    if kind == "train" and old.get("warm_start") is not None:
        old["use_stored_data"] = True
    pipeline = old.pop("pipeline", None) if kind == "verify" else None
    if pipeline is not None:
        old.update(pipeline_train_run=pipeline["train_run"], role=pipeline["role"])
    return old


def _convert(change: Any) -> None:
    connection = op.get_bind()
    rows = connection.execute(sa.select(runs.c.id, runs.c.kind, runs.c.options)).all()
    for run_id, kind, options in rows:
        new = change(kind, options or {})
        if new != (options or {}):
            connection.execute(runs.update().where(runs.c.id == run_id).values(options=new))


def upgrade() -> None:
    _convert(typed)


def downgrade() -> None:
    _convert(untyped)
