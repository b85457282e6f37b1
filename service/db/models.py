"""SQLAlchemy 2 typed models: everything that matters lives in these tables.

Arrays (observations, actions, raw actuator values, shots) are stored as little-endian
float64 bytes: exact (no decimal round trip), compact, and a run's 100 000 transitions
decode with one `np.frombuffer` per column instead of parsing JSON row by row.
"""

from __future__ import annotations

import datetime as dt
import enum
from typing import Any, ClassVar

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    false,
    text,
    true,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column

# Integer on SQLite so that the primary key is the rowid (autoincrement), BIGINT elsewhere.
BigId = BigInteger().with_variant(Integer(), "sqlite")

NAMING = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

RUN_KINDS = ("train", "verify", "correct")
SOURCES = ("real", "imported")


class RunStatus(enum.StrEnum):
    """A run's state, the one vocabulary of models, jobs, schemas, routers and the page.

    `succeeded` means the run did what it was asked (a training whose verification reached its
    target, a verification that met it, a correction that reached the target, confirmed);
    `not_reached` is a clean run that missed its target; `not_verified` a training on a dataset that used its
    budget: nothing on the machine has checked its policy yet, so it did not do what a training is for."""

    QUEUED = "queued"
    RUNNING = "running"
    PAUSED = "paused"  # the safety layer waits for the beam
    SUCCEEDED = "succeeded"
    NOT_REACHED = "not_reached"
    NOT_VERIFIED = "not_verified"
    FAILED = "failed"
    CANCELLED = "cancelled"


LIVE_STATUSES = (RunStatus.RUNNING, RunStatus.PAUSED)  # claimed, and its job is alive
ACTIVE_STATUSES = (RunStatus.QUEUED, *LIVE_STATUSES)
FINISHED_STATUSES = (RunStatus.SUCCEEDED, RunStatus.NOT_REACHED, RunStatus.NOT_VERIFIED, RunStatus.FAILED,
                     RunStatus.CANCELLED)
RUN_STATUSES = tuple(RunStatus)


def utcnow() -> dt.datetime:
    return dt.datetime.now(dt.UTC)


class Base(DeclarativeBase):
    metadata = MetaData(naming_convention=NAMING)
    type_annotation_map: ClassVar[dict[Any, Any]] = {dict[str, Any]: JSON, list[Any]: JSON}


class Machine(Base):
    __tablename__ = "machines"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    backend: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Dataset(Base):
    __tablename__ = "datasets"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(256), unique=True)
    machine: Mapped[str | None] = mapped_column(String(128))
    format: Mapped[str] = mapped_column(String(16))  # pickle | npz | csv
    n_transitions: Mapped[int] = mapped_column(Integer, default=0)
    sha256: Mapped[str] = mapped_column(String(64))  # of the uploaded file
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Policy(Base):
    __tablename__ = "policies"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    machine: Mapped[str] = mapped_column(String(128), index=True)
    algorithm: Mapped[str] = mapped_column(String(64))
    run_id: Mapped[int | None] = mapped_column(Integer)  # the run that made it (no FK: runs point here)
    kind: Mapped[str] = mapped_column(String(16), default="final")  # checkpoint | final
    steps: Mapped[int] = mapped_column(Integer, default=0)  # real training steps behind these weights
    weights: Mapped[bytes] = mapped_column(LargeBinary)
    sha256: Mapped[str] = mapped_column(String(64))
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    active: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


# At most one active policy per machine, enforced by the database on both backends (partial unique index).
Index(
    "uq_policies_active_machine", Policy.machine, unique=True,
    sqlite_where=text("active"), postgresql_where=text("active"),
)


class Run(Base):
    __tablename__ = "runs"
    __table_args__ = (Index("ix_runs_machine_line", "machine", "status", "queued_at"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(16))  # train | verify | correct
    machine: Mapped[str] = mapped_column(String(128), index=True)
    algorithm: Mapped[str] = mapped_column(String(64))  # agent name, or optimiser for corrections
    budget: Mapped[int] = mapped_column(Integer, default=0)  # real steps (train) / episodes (verify) / steps (correct)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)  # the algorithm's config
    options: Mapped[dict[str, Any]] = mapped_column(default=dict)  # seed, verification settings, ...
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id"))
    policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))  # input of verify/correct
    schedule_id: Mapped[int | None] = mapped_column(ForeignKey("schedules.id"))
    status: Mapped[str] = mapped_column(String(16), default=RunStatus.QUEUED, index=True)
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False, server_default=false())
    progress: Mapped[dict[str, Any]] = mapped_column(default=dict)
    metrics: Mapped[dict[str, Any]] = mapped_column(default=dict)
    error: Mapped[str | None] = mapped_column(Text)
    worker: Mapped[str | None] = mapped_column(String(256))
    created_by: Mapped[str | None] = mapped_column(String(128))  # API key name (auth issue)
    attempts: Mapped[int] = mapped_column(Integer, default=0)
    result_policy_id: Mapped[int | None] = mapped_column(ForeignKey("policies.id"))
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    # a machine's runs take it in the order they were queued (service.runs.line): created, or resumed (0008)
    queued_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    started_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    finished_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    heartbeat_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))


class Episode(Base):
    __tablename__ = "episodes"

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)  # 0, 1, ... within the run
    length: Mapped[int] = mapped_column(Integer, default=0)
    success: Mapped[bool | None] = mapped_column(Boolean)
    initial_intensity: Mapped[float | None] = mapped_column(Float)
    final_intensity: Mapped[float | None] = mapped_column(Float)
    started_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    ended_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))


class TransitionRow(Base):
    """The replay store: one row per real (or imported) transition, in the order it happened."""

    __tablename__ = "transitions"
    __table_args__ = (
        Index("ix_transitions_run_order", "run_id", "id"),
        Index("ix_transitions_dataset_order", "dataset_id", "id"),
    )

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"))
    episode_id: Mapped[int | None] = mapped_column(ForeignKey("episodes.id", ondelete="CASCADE"))
    dataset_id: Mapped[int | None] = mapped_column(ForeignKey("datasets.id", ondelete="CASCADE"))
    machine: Mapped[str | None] = mapped_column(String(128), index=True)
    step: Mapped[int] = mapped_column(Integer)  # within the episode (run) or the dataset (import)
    obs: Mapped[bytes] = mapped_column(LargeBinary)
    action: Mapped[bytes] = mapped_column(LargeBinary)
    reward: Mapped[float] = mapped_column(Float)
    next_obs: Mapped[bytes] = mapped_column(LargeBinary)
    terminated: Mapped[bool] = mapped_column(Boolean)
    truncated: Mapped[bool] = mapped_column(Boolean)
    raw_actuators: Mapped[bytes | None] = mapped_column(LargeBinary)  # read-back after the action
    # The normalised settings the env had commanded before and after the action, and the raw set-point
    # it sent (0004): with a stale read-back these, not obs/next_obs, are where the machine was.
    command: Mapped[bytes | None] = mapped_column(LargeBinary)
    next_command: Mapped[bytes | None] = mapped_column(LargeBinary)
    commanded_raw: Mapped[bytes | None] = mapped_column(LargeBinary)
    intensity: Mapped[float | None] = mapped_column(Float)
    shots: Mapped[bytes | None] = mapped_column(LargeBinary)
    source: Mapped[str] = mapped_column(String(16))  # real | imported
    # False when the safety layer paused the step (beam off): kept for the record, not learned from.
    learnable: Mapped[bool] = mapped_column(Boolean, default=True, server_default=true())
    time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class Schedule(Base):
    __tablename__ = "schedules"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    machine: Mapped[str] = mapped_column(String(128))
    cron: Mapped[str] = mapped_column(String(128))
    algorithm: Mapped[str] = mapped_column(String(64))
    budget: Mapped[int] = mapped_column(Integer)
    params: Mapped[dict[str, Any]] = mapped_column(default=dict)
    options: Mapped[dict[str, Any]] = mapped_column(default=dict)  # verify_episodes, seed, ...
    enabled: Mapped[bool] = mapped_column(Boolean, default=True)
    last_fired_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    next_due_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)


class AuditEvent(Base):
    """Every actuator write (when, by which run and key, from which raw setting to which), and every
    promotion, schedule change and key change (0006: those carry `details`, and no setting)."""

    __tablename__ = "audit_events"

    id: Mapped[int] = mapped_column(BigId, primary_key=True)
    time: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow, index=True)
    machine: Mapped[str | None] = mapped_column(String(128))  # None: a key change
    run_id: Mapped[int | None] = mapped_column(ForeignKey("runs.id", ondelete="SET NULL"), index=True)
    api_key_name: Mapped[str | None] = mapped_column(String(128))
    old_raw: Mapped[list[Any] | None] = mapped_column(JSON)  # None: not an actuator event
    new_raw: Mapped[list[Any] | None] = mapped_column(JSON)
    # 'write' (a run's actuator write), 'fault:<kind>' (an injected fault on a simulated machine) (0005);
    # 'promote', 'promote:forced', 'schedule:create', 'schedule:delete', 'key:create', 'key:revoke' (0006)
    event: Mapped[str] = mapped_column(String(32), default="write", server_default="write")
    details: Mapped[dict[str, Any] | None] = mapped_column(JSON)


class MachineStateRow(Base):
    """The one state of a simulated machine, shared by every API process and worker (0005).

    `state` is the simulator's snapshot as JSON (machine_interface.shared); every access increments
    `version` first, which row-locks it (PostgreSQL) or takes the write lock (SQLite) until commit."""

    __tablename__ = "machine_states"

    machine: Mapped[str] = mapped_column(String(128), primary_key=True)
    backend: Mapped[str] = mapped_column(String(64))
    state: Mapped[str | None] = mapped_column(Text)
    version: Mapped[int] = mapped_column(BigInteger, default=0)
    updated_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))


class MachineLease(Base):
    """Who may write to a machine now: the fencing token, incremented by every claim.

    Kept in SQL, not Redis: Redis here runs without persistence, so a restart would reset a
    Redis counter and let an old holder's token look current again. Every machine write
    checks (and row-locks) this row in the transaction that also writes its audit row."""

    __tablename__ = "machine_leases"

    machine: Mapped[str] = mapped_column(String(128), primary_key=True)
    token: Mapped[int] = mapped_column(BigInteger, default=0)
    holder_run_id: Mapped[int | None] = mapped_column(Integer)  # no FK: a lease outlives a deleted run
    holder: Mapped[str | None] = mapped_column(String(256))  # worker (host:pid:thread)
    claimed_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
    last_write_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))


class ApiKey(Base):
    __tablename__ = "api_keys"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(128), unique=True)
    role: Mapped[str] = mapped_column(String(16))  # viewer | operator | admin
    key_hash: Mapped[str] = mapped_column(String(128))
    created_at: Mapped[dt.datetime] = mapped_column(DateTime(timezone=True), default=utcnow)
    revoked_at: Mapped[dt.datetime | None] = mapped_column(DateTime(timezone=True))
