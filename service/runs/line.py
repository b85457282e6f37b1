"""A machine's line: which of its runs drives it next, decided in SQL, never by the queue's order.

A job on the queue is only a ticket: "a run of this machine may be ready". The worker that takes it
claims the run whose turn it is (`claim_turn`), which may be another run of the same machine, or
none, and then it holds nothing: a run that is not next stays `queued` and no worker waits for it.
When a run lets the machine go, the worker that ran it claims the next in line itself
(`service.runs.handlers`); the reconciler (`service.runs.reconcile`) gives a ticket to any free
machine's first in line that has none, so a lost ticket delays a run by one reconciler period and
never stops it. Of the three ways to keep a line moving (claim in order, release and re-queue, hand
the machine on) this is the first: a worker never waits on a run, so no number of workers and no
order of tickets in Redis can deadlock it, and nothing depends on Redis keeping its queue's order.

The order: a correction that pre-empts the training holding the machine goes first (it waits only
for the training's next step), then the runs in the order they were queued (`queued_at`: created,
or resumed; then id). A resumed training takes its place at the end of the line, behind the
corrections asked for before it. Nothing is claimed while a run holds the machine (running, or
paused: it keeps its place), so a worker never holds a run that waits for one it cannot see start,
and the line cannot deadlock whatever the number of workers.

Two claims of one machine are serialised, so two workers can never both see the machine free: on
PostgreSQL by a transaction-scoped advisory lock named after the machine, on SQLite by its write lock.
Not by the machine's lease row (service.fencing): a writer holds that row for the length of each write,
and a worker frozen inside a write (SIGSTOP) would then stop every claim of the machine until it woke.
With the advisory lock the line moves on past a dead holder at once; the next run's fencing token still
waits for the frozen write's transaction to end (the woken writer finishes that write, audited, and is
fenced out of its next), so no write of two runs can interleave.
"""

from __future__ import annotations

import datetime as dt
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.exc import IntegrityError, OperationalError
from sqlalchemy.orm import Session

from service.db.models import ACTIVE_STATUSES, LIVE_STATUSES, MachineLease, Run, RunStatus, utcnow
from service.runs.requests import correct_options, preempted_run

CLAIM_LOCK_TIMEOUT_MS = 1000  # a claim waits this long behind a write in progress, then leaves the line as it is


def uses_machine(run: Any) -> bool:
    """Offline training (on a dataset) is the only kind that leaves the machine alone."""
    return not (run.kind == "train" and run.dataset_id is not None)


def run_by(run: Any) -> str | None:
    """The process that runs this run itself (`beamtune correct --local`), not a worker."""
    return correct_options(run).run_by if run.kind == "correct" else None


def _aware(value: dt.datetime | None) -> dt.datetime:
    if value is None:
        return dt.datetime.min.replace(tzinfo=dt.UTC)
    return value.replace(tzinfo=dt.UTC) if value.tzinfo is None else value


def line_key(run: Any) -> tuple[bool, dt.datetime, int]:
    """Sort key of a machine's queued runs: pre-empting corrections, then queued time, then id."""
    return (preempted_run(run) is None, _aware(run.queued_at), int(run.id))


def next_in_line(active: Sequence[Any]) -> Any | None:
    """The run whose turn it is among a machine's active machine runs, or None: the machine is held.

    While a run holds the machine only a correction that pre-empts that training may be claimed (it
    waits for the training's next step, which hands the machine over)."""
    live = [r for r in active if r.status in LIVE_STATUSES]
    queued = sorted((r for r in active if r.status == RunStatus.QUEUED), key=line_key)
    if not live:
        return queued[0] if queued else None
    if len(live) == 1 and live[0].kind == "train" and live[0].status == RunStatus.RUNNING:
        return next((r for r in queued if preempted_run(r) == live[0].id), None)
    return None


def machine_line(session: Session, machine: str) -> list[Run]:
    """The machine's active machine runs: the one that holds it, and those in line, in line order."""
    rows = session.scalars(select(Run).where(Run.machine == machine, Run.status.in_(ACTIVE_STATUSES))).all()
    active = [r for r in rows if uses_machine(r)]
    return sorted(active, key=lambda r: (r.status == RunStatus.QUEUED, *line_key(r)))


@dataclass(frozen=True)
class Claim:
    run_id: int
    worker: str
    attempt: int


def claim_turn(engine: Engine, run_id: int, worker: str, *, only: bool = False) -> Claim | None:
    """Claim, for `worker`, the run whose turn it is on the machine of run `run_id` (offline: that run
    itself); None when no run may start now. With `only`, claim `run_id` or nothing (a process that
    runs its own correction never runs another's). A run that some process runs itself (`run_by`)
    is claimed only by that process: its place in the line is kept and the line waits for it."""
    with engine.connect() as connection:
        row = connection.execute(select(Run.machine, Run.kind, Run.dataset_id, Run.status)
                                 .where(Run.id == run_id)).first()
        if row is None:
            return None
        if not uses_machine(row):
            return _claim(connection, run_id, worker) if row.status == RunStatus.QUEUED else None
        _ensure_lease_row(connection, row.machine)
        try:
            with connection.begin():
                # the machine's claim lock until the commit: an advisory lock on PostgreSQL, SQLite's write lock
                if engine.dialect.name == "postgresql":
                    connection.exec_driver_sql(f"SET LOCAL lock_timeout = {CLAIM_LOCK_TIMEOUT_MS}")
                    connection.execute(select(func.pg_advisory_xact_lock(func.hashtext(f"beamtune-line:{row.machine}"))))
                else:
                    connection.execute(update(MachineLease).where(MachineLease.machine == row.machine)
                                       .values(machine=MachineLease.machine))
                with Session(bind=connection) as session:
                    active = [r for r in session.scalars(select(Run).where(
                        Run.machine == row.machine, Run.status.in_(ACTIVE_STATUSES))).all() if uses_machine(r)]
                    turn = next_in_line(active)
                    if turn is None or (only and turn.id != run_id):
                        return None
                    owner = run_by(turn)
                    if owner is not None and (not only or turn.id != run_id):
                        return None  # its own process claims it
                    turn_id = int(turn.id)
                claimed = _claim(connection, turn_id, worker, commit=False)
        except OperationalError:  # a write held the machine's row past the lock timeout: the line stays as it is
            return None
        return claimed


def _claim(connection: Any, run_id: int, worker: str, commit: bool = True) -> Claim | None:
    now = utcnow()
    result = connection.execute(update(Run).where(Run.id == run_id, Run.status == RunStatus.QUEUED).values(
        status=RunStatus.RUNNING, worker=worker, started_at=now, heartbeat_at=now, attempts=Run.attempts + 1,
        error=None, finished_at=None))
    attempt = connection.scalar(select(Run.attempts).where(Run.id == run_id)) if result.rowcount else None
    if commit:
        connection.commit()
    return Claim(run_id, worker, int(attempt)) if attempt is not None else None


def _ensure_lease_row(connection: Any, machine: str) -> None:
    if connection.scalar(select(MachineLease.machine).where(MachineLease.machine == machine)) is not None:
        connection.rollback()
        return
    try:
        connection.execute(insert(MachineLease).values(machine=machine, token=0))
        connection.commit()
    except IntegrityError:  # another claim made it first
        connection.rollback()


def first_in_line(session: Session, machine: str) -> Run | None:
    """The run that may start on `machine` now and that a worker may run (None: held, empty, or the
    next is run by its own process)."""
    turn = next_in_line(machine_line(session, machine))
    return turn if turn is not None and run_by(turn) is None else None


@dataclass(frozen=True)
class Stall:
    machine: str
    queued: int
    since: dt.datetime
    seconds: float
    holder: int | None


def stalled_machines(session: Session, lease_s: float, now: dt.datetime | None = None) -> list[Stall]:
    """Machines with runs in line and no progress for longer than a lease: no heartbeat of the run
    that holds them, no run started or ended, and the first in line queued before that."""
    now = now or utcnow()
    rows = session.scalars(select(Run).where(Run.status.in_(ACTIVE_STATUSES))).all()
    by_machine: dict[str, list[Run]] = {}
    for run in rows:
        if uses_machine(run):
            by_machine.setdefault(run.machine, []).append(run)
    stalls = []
    for machine, active in sorted(by_machine.items()):
        queued = [r for r in active if r.status == RunStatus.QUEUED]
        if not queued:
            continue
        live = [r for r in active if r.status in LIVE_STATUSES]
        marks = [_aware(min((r.queued_at for r in queued), key=_aware))]
        marks += [_aware(r.heartbeat_at or r.started_at) for r in live]
        last_end = session.scalar(select(Run.finished_at).where(Run.machine == machine,
                                                               Run.finished_at.is_not(None))
                                  .order_by(Run.finished_at.desc()).limit(1))
        if last_end is not None:
            marks.append(_aware(last_end))
        since = max(marks)
        seconds = (now - since).total_seconds()
        if seconds > lease_s:
            stalls.append(Stall(machine, len(queued), since, seconds, live[0].id if live else None))
    return stalls
