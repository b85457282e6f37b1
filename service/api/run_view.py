"""Runs and policies as the API shows them: the row, plus what needs a query (not in the schema): a run's
outcome in words and what it waits for, a policy's verification."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy.orm import Session

from service.api.schemas import PolicyOut, QueuedBehind, RunOut, VerificationOut
from service.db.models import Policy, Run
from service.run_summary import describe, outcome, progress_text, queued_behind
from service.store import Verification, verifications


def run_out(session: Session, run: Run) -> RunOut:
    """`RunOut` of `run`; a queued machine run says behind which run it waits (one query, queued runs only)."""
    out = RunOut.model_validate(run)
    said = outcome(run)
    if said is not None:
        out.outcome, out.outcome_tone = said
    ahead = queued_behind(session, run)
    if ahead is not None:
        verb = "pre-empting" if run.options.get("preempts") == ahead.id else "queued behind"
        out.queued_behind = QueuedBehind(id=ahead.id, kind=ahead.kind, algorithm=ahead.algorithm,
                                         status=ahead.status, progress=progress_text(ahead),
                                         text=f"{verb} {describe(session, ahead)}")
    return out


def verification_out(v: Verification) -> VerificationOut:
    return VerificationOut(verified=v.verified, confirmed=v.confirmed, episodes=v.episodes, needed=v.needed,
                           success_rate=v.success_rate, runs=list(v.runs), text=v.words())


def policies_out(session: Session, policies: Sequence[Policy]) -> list[PolicyOut]:
    """`PolicyOut` of each, with its verification (two queries for the whole page)."""
    found = verifications(session, policies)
    return [PolicyOut.model_validate(p).model_copy(update={"verification": verification_out(found[p.id])})
            for p in policies]
