"""One writer per machine: fencing tokens in SQL, checked immediately before every write.

The Redis lock (service.locks) decides who *should* drive a machine; it has a lease, and a
holder that was paused (SIGSTOP, swap, a long GC) can wake up after its lease ran out still
believing it holds the machine. So every claim increments the machine's fencing token in
SQL (`claim_machine`), and every write (`SqlWriteGuard.guarded`, called by the safety layer
just before the backend write) runs inside a transaction that first updates the lease row
*where the token is still ours* — zero rows means another run has claimed the machine, and
the write is refused. The same transaction writes the audit row and commits after the
backend write. The row lock it holds makes a concurrent claim wait until that write is done
and audited, so the window between the check and the hardware write is closed against other
Beamtune writers; what remains is a database that fails after the hardware write and before
the commit (the write happened, its audit row is lost, the run fails).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Connection, Engine, insert, select, update
from sqlalchemy.exc import IntegrityError, OperationalError, SQLAlchemyError

from machine_interface.errors import FencedOut
from service.db.ambient import Ambient, within
from service.db.models import AuditEvent, MachineLease, utcnow

CLAIM_LOCK_TIMEOUT_MS = 1000  # a claim waits this long behind a writer's open transaction, then retries


class LeaseLost(FencedOut):
    """The run's machine lease could not be renewed (Redis gone, or the run was reaped)."""


def claim_machine(engine: Engine, machine: str, run_id: int, holder: str) -> int | None:
    """Take the machine's next fencing token for `run_id`; None when a writer's transaction is in
    the way (the caller retries; it happens only while a paused old holder sits inside a write)."""
    with engine.connect() as connection:
        try:
            with connection.begin():
                if engine.dialect.name == "postgresql":
                    connection.exec_driver_sql(f"SET LOCAL lock_timeout = {CLAIM_LOCK_TIMEOUT_MS}")
                exists = connection.scalar(select(MachineLease.machine).where(MachineLease.machine == machine))
                if exists is None:
                    connection.execute(insert(MachineLease).values(machine=machine, token=0))
                token = connection.scalar(
                    update(MachineLease).where(MachineLease.machine == machine)
                    .values(token=MachineLease.token + 1, holder_run_id=run_id, holder=holder, claimed_at=utcnow())
                    .returning(MachineLease.token)
                )
        except (OperationalError, IntegrityError):  # lock timeout, or another claim created the row first
            return None
    return int(token) if token is not None else None


def current_holder(engine: Engine, machine: str) -> tuple[int, int | None] | None:
    """(token, holder run id) of the machine's lease, for reports and tests."""
    with engine.connect() as connection:
        row = connection.execute(
            select(MachineLease.token, MachineLease.holder_run_id).where(MachineLease.machine == machine)
        ).first()
    return None if row is None else (int(row[0]), row[1])


class SqlWriteGuard:
    """The safety layer's `WriteGuard` for a service run: token check and audit row, one transaction."""

    def __init__(
        self, engine: Engine, machine: str, run_id: int, token: int, api_key_name: str | None,
        lease_lost: Callable[[], str | None],
    ) -> None:
        self.engine, self.machine, self.run_id, self.token = engine, machine, run_id, token
        self.api_key_name = api_key_name
        self.lease_lost = lease_lost  # a reason once the lease could not be renewed, else None
        self._connection: Connection | None = None

    def _connect(self) -> Connection:
        if self._connection is None or self._connection.closed:
            self._connection = self.engine.connect()
        return self._connection

    @contextlib.contextmanager
    def guarded(self, old: NDArray[np.float64], new: NDArray[np.float64]) -> Iterator[None]:
        reason = self.lease_lost()
        if reason is not None:
            raise LeaseLost(f"write refused: {reason}")
        try:
            connection = self._connect()
            transaction = connection.begin()
        except SQLAlchemyError as exc:
            raise FencedOut(f"write refused: the fencing token cannot be read ({_first_line(exc)})") from None
        try:
            held = connection.execute(
                update(MachineLease).where(
                    MachineLease.machine == self.machine, MachineLease.token == self.token,
                    MachineLease.holder_run_id == self.run_id,
                ).values(last_write_at=utcnow())
            ).rowcount
        except SQLAlchemyError as exc:
            transaction.rollback()
            raise FencedOut(f"write refused: the fencing token cannot be read ({_first_line(exc)})") from None
        if held != 1:
            transaction.rollback()
            holder = current_holder(self.engine, self.machine)
            raise FencedOut(
                f"write refused: run {self.run_id} was fenced out of machine '{self.machine}' (its token {self.token}; "
                f"the machine now belongs to run {holder[1] if holder else None} with token "
                f"{holder[0] if holder else None})"
            )
        ambient = Ambient(connection)
        try:
            with within(ambient):
                yield  # the backend write (a simulator's shared state is written in this transaction)
            connection.execute(insert(AuditEvent).values(
                time=utcnow(), machine=self.machine, run_id=self.run_id, api_key_name=self.api_key_name,
                old_raw=[float(v) for v in old], new_raw=[float(v) for v in new],
            ))
            transaction.commit()
        except BaseException:
            if transaction.is_active:
                transaction.rollback()
            for store_anyway in ambient.after_rollback:  # what the backend did happened, audited or not
                with contextlib.suppress(Exception):
                    store_anyway()
            raise

    def close(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None


def _first_line(exc: BaseException) -> str:
    return (str(exc).splitlines() or [type(exc).__name__])[0]
