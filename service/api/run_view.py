"""A run as the API shows it: the row, plus what it waits for (needs a query, so not in the schema)."""

from __future__ import annotations

from sqlalchemy.orm import Session

from service.api.schemas import QueuedBehind, RunOut
from service.db.models import Run
from service.run_summary import describe, progress_text, queued_behind


def run_out(session: Session, run: Run) -> RunOut:
    """`RunOut` of `run`; a queued machine run says behind which run it waits (one query, queued runs only)."""
    out = RunOut.model_validate(run)
    ahead = queued_behind(session, run)
    if ahead is not None:
        out.queued_behind = QueuedBehind(id=ahead.id, kind=ahead.kind, algorithm=ahead.algorithm,
                                         status=ahead.status, progress=progress_text(ahead),
                                         text=f"queued behind {describe(session, ahead)}")
    return out
