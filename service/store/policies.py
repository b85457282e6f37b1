"""Policies (weights with their hash and metrics): save, read, list, and the one active per machine."""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from service.db.models import Policy


def save_policy(
    session: Session, *, machine: str, algorithm: str, weights: bytes, run_id: int | None, kind: str, steps: int,
    metrics: dict[str, Any] | None = None,
) -> Policy:
    policy = Policy(
        machine=machine, algorithm=algorithm, weights=weights, sha256=hashlib.sha256(weights).hexdigest(),
        run_id=run_id, kind=kind, steps=steps, metrics=metrics or {},
    )
    session.add(policy)
    session.flush()
    return policy


def get_policy(session: Session, policy_id: int) -> Policy | None:
    return session.get(Policy, policy_id)


def latest_checkpoint(session: Session, run_id: int) -> Policy | None:
    """The last weights a run stored (a checkpoint or its final policy): where a resume starts."""
    return session.scalar(select(Policy).where(Policy.run_id == run_id).order_by(Policy.id.desc()).limit(1))


def list_policies(
    session: Session, *, machine: str | None = None, kind: str | None = None, active: bool | None = None,
    limit: int = 50, offset: int = 0,
) -> tuple[Sequence[Policy], int]:
    """A page of policies, newest first, and the total that match."""
    query = select(Policy)
    if machine:
        query = query.where(Policy.machine == machine)
    if kind:
        query = query.where(Policy.kind == kind)
    if active is not None:
        query = query.where(Policy.active.is_(active))
    total = session.scalar(select(func.count()).select_from(query.subquery())) or 0
    return session.scalars(query.order_by(Policy.id.desc()).limit(limit).offset(offset)).all(), total


def activate_policy(session: Session, policy: Policy) -> None:
    """Make `policy` the one active policy of its machine (the partial unique index guards the rule)."""
    current = update(Policy).where(Policy.machine == policy.machine, Policy.active.is_(True))
    session.execute(current.values(active=False))
    session.flush()
    policy.active = True
    session.flush()


def active_policy(session: Session, machine: str) -> Policy | None:
    return session.scalar(select(Policy).where(Policy.machine == machine, Policy.active.is_(True)))
