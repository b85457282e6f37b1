"""A run as the API shows it: the row, plus what needs a query (its outcome in words, what it waits
for). Routers only turn this into HTTP; the page and the CLI read the same JSON."""

from __future__ import annotations

import datetime as dt
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy.orm import Session

from service.db.models import Run, RunStatus
from service.runs.read import describe, outcome, progress_text, queued_behind
from service.runs.requests import preempted_run


class QueuedBehind(BaseModel):
    """The run a queued machine run waits for (it holds the machine, or is queued before it)."""

    id: int
    kind: str
    algorithm: str
    status: RunStatus
    progress: str = Field(description="how far it is, in words")
    text: str = Field(description="'queued behind run 12 (train naf2, running, 40/500 steps)'")


class RunOut(BaseModel):
    model_config = ConfigDict(from_attributes=True)

    id: int
    kind: str
    machine: str
    algorithm: str
    budget: int
    params: dict[str, Any]
    options: dict[str, Any]
    dataset_id: int | None
    policy_id: int | None
    schedule_id: int | None
    status: RunStatus
    cancel_requested: bool
    progress: dict[str, Any]
    metrics: dict[str, Any]
    error: str | None
    worker: str | None
    attempts: int
    created_by: str | None
    result_policy_id: int | None
    created_at: dt.datetime
    started_at: dt.datetime | None
    finished_at: dt.datetime | None
    heartbeat_at: dt.datetime | None
    queued_behind: QueuedBehind | None = Field(None, description="queued machine runs: the run they wait for")
    outcome: str | None = Field(None, description="a finished run's result in words: 'solved at N steps', "
                                                  "'budget used, best verification x', 'verification success x "
                                                  "of target y', 'reached the target (confirmed ...)', ...")
    outcome_tone: Literal["good", "warn", "bad", "neutral"] | None = Field(
        None, description="good: did what was asked; warn: missed its target; bad: failed; neutral: neither")


def run_out(session: Session, run: Run) -> RunOut:
    """`RunOut` of `run`; a queued machine run says behind which run it waits (one query, queued runs only)."""
    out = RunOut.model_validate(run)
    said = outcome(run)
    if said is not None:
        out.outcome, out.outcome_tone = said
    ahead = queued_behind(session, run)
    if ahead is not None:
        verb = "pre-empting" if preempted_run(run) == ahead.id else "queued behind"
        out.queued_behind = QueuedBehind(id=ahead.id, kind=ahead.kind, algorithm=ahead.algorithm,
                                         status=ahead.status, progress=progress_text(ahead),
                                         text=f"{verb} {describe(session, ahead)}")
    return out
