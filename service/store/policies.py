"""Policies (weights with their hash and metrics): save, read, list, and the one active per machine."""

from __future__ import annotations

import datetime as dt
import hashlib
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import func, select, update
from sqlalchemy.orm import Session

from service.db.models import Episode, Policy, Run, RunStatus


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


VERIFIED_EPISODES = 20  # confirmed episodes of one verification run on the machine that make a policy "verified"


@dataclass(frozen=True)
class Verification:
    """A policy's standing for promotion: its best verification run on its machine since its training ended.

    Only verification runs count (not the training's own closing verification: that ran inside the
    training), on the policy's machine, that ran to their end after the training ended; an episode
    counts when the success rule confirmed its success (repeated readings, machine_interface.success).
    The evidence is one run's: `needed` confirmed episodes in a single verification. Runs are never
    pooled, since a second run of the same seeded starts repeats the first rather than adding to it;
    the figures are those of the run with the most confirmed episodes (the latest on a tie), `run`.
    A policy whose training is still running has none."""

    confirmed: int
    episodes: int
    runs: tuple[int, ...]
    since: dt.datetime | None
    run: int | None = None
    needed: int = VERIFIED_EPISODES

    @property
    def verified(self) -> bool:
        return self.confirmed >= self.needed

    @property
    def success_rate(self) -> float | None:
        return self.confirmed / self.episodes if self.episodes else None

    def words(self) -> str:
        if self.since is None:
            return "not verified: its training has not ended"
        if not self.episodes:
            return f"not verified: no verification on the machine since its training ended ({self.needed} " \
                   "confirmed episodes of one run needed)"
        head = "verified" if self.verified else "not verified"
        others = len(self.runs) - 1
        return (f"{head}: {self.confirmed} confirmed of {self.episodes} episodes in verification run {self.run} "
                f"({self.needed} needed in one run" + (f"; its best of {len(self.runs)} runs" if others else "") + ")")


def verifications(session: Session, policies: Sequence[Policy]) -> dict[int, Verification]:
    """`Verification` of each policy, in two queries whatever their number (the policy list asks for 50)."""
    if not policies:
        return {}
    train_ids = {p.run_id for p in policies if p.run_id is not None}
    ended: dict[int | None, dt.datetime | None] = dict(
        session.execute(select(Run.id, Run.finished_at).where(Run.id.in_(train_ids))).all()
    ) if train_ids else {}
    rows = session.execute(
        select(Run.policy_id, Run.id, Run.machine, Run.started_at, Episode.success)
        .join(Episode, Episode.run_id == Run.id)
        .where(Run.kind == "verify", Run.policy_id.in_([p.id for p in policies]),
               Run.status.in_((RunStatus.SUCCEEDED, RunStatus.NOT_REACHED)))
    ).all()
    out: dict[int, Verification] = {}
    for policy in policies:
        # from the end of its training (None: still running); imported weights, or a training run deleted
        # since: from when the weights were stored
        since = _utc(ended.get(policy.run_id, policy.created_at))
        by_run: dict[int, list[bool]] = {}
        for policy_id, run_id, machine, started, success in rows:
            if (policy_id == policy.id and machine == policy.machine and since is not None
                    and started is not None and _utc(started) >= since):  # type: ignore[operator]
                by_run.setdefault(int(run_id), []).append(bool(success))
        best = max(by_run, key=lambda run_id: (sum(by_run[run_id]), run_id)) if by_run else None
        episodes = by_run[best] if best is not None else []
        out[policy.id] = Verification(confirmed=sum(episodes), episodes=len(episodes), runs=tuple(sorted(by_run)),
                                      since=since, run=best)
    return out


def verification(session: Session, policy: Policy) -> Verification:
    return verifications(session, [policy])[policy.id]


def _utc(value: dt.datetime | None) -> dt.datetime | None:
    """SQLite hands back naive datetimes; every time here is UTC."""
    return value.replace(tzinfo=dt.UTC) if value is not None and value.tzinfo is None else value
