"""A run as the API shows it: the row, its outcome in words, and what it waits for (a query: not in the schema)."""

from __future__ import annotations

from sqlalchemy.orm import Session

from service.api.schemas import QueuedBehind, RunOut
from service.db.models import Run
from service.run_summary import describe, outcome, progress_text, queued_behind


def run_out(session: Session, run: Run) -> RunOut:
    """`RunOut` of `run`; a queued machine run says behind which run it waits (one query, queued runs only)."""
    out = RunOut.model_validate(run)
    said = outcome(run)
    if said is not None:
        out.outcome, out.outcome_tone = said
    ahead = queued_behind(session, run)
    if ahead is not None:
        out.queued_behind = QueuedBehind(id=ahead.id, kind=ahead.kind, algorithm=ahead.algorithm,
                                         status=ahead.status, progress=progress_text(ahead),
                                         text=f"queued behind {describe(session, ahead)}")
    return out
