"""Policies as the API shows them: the row, plus its verification (which needs a query)."""

from __future__ import annotations

from collections.abc import Sequence

from sqlalchemy.orm import Session

from service.api.schemas import PolicyOut, VerificationOut
from service.db.models import Policy
from service.store import Verification, verifications


def verification_out(v: Verification) -> VerificationOut:
    return VerificationOut(verified=v.verified, confirmed=v.confirmed, episodes=v.episodes, needed=v.needed,
                           success_rate=v.success_rate, run=v.run, runs=list(v.runs), text=v.words())


def policies_out(session: Session, policies: Sequence[Policy]) -> list[PolicyOut]:
    """`PolicyOut` of each, with its verification (two queries for the whole page)."""
    found = verifications(session, policies)
    return [PolicyOut.model_validate(p).model_copy(update={"verification": verification_out(found[p.id])})
            for p in policies]
