"""One run lifecycle for every kind: claim, heartbeat, machine lock and fencing token, checkpoint, finish.

`service.runs.handlers.execute_run(run_id)` is what RQ calls on a worker and what embedded
mode calls in a thread of the API process: the same code either way. The lifecycle is given
the function that picks a run's handler, so it imports no handler. A job claims its run, keeps a
heartbeat (and its progress) in the run row, holds the machine lock and the machine's
fencing token while it drives a machine (every write is checked against the token, see
service.fencing), and hands the run to its kind's handler (service.runs.handlers), which
records every real transition through the replay store and checkpoints the agent. The run
ends as succeeded (it did what it was asked), not_reached (a clean run that missed its
target), not_verified (a training on a dataset: no verification on the machine has tried its
policy), failed (with the reason) or cancelled. A run that lost its lease or was fenced out
writes nothing more, restores nothing and saves no policy.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import socket
import threading
import time
import traceback
from collections.abc import Callable
from typing import Any, ClassVar, Protocol

from sqlalchemy import Engine, func, or_, select, update
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import Session, sessionmaker

from agents.base import Agent, Interrupted
from machine_interface.config import AnyMachineConfig, get_machine_config
from machine_interface.errors import FencedOut
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import (
    LIVE_STATUSES,
    AuditEvent,
    Run,
    RunStatus,
    TransitionRow,
    utcnow,
)
from service.fencing import LeaseLost, SqlWriteGuard, claim_machine
from service.locks import LocalMachineLock, MachineLock, RedisMachineLock, redis_client
from service.logs import job_context
from service.machine_state import make_shared_env
from service.runs.line import Claim, run_by, uses_machine
from service.settings import Settings
from service.store import Recorder, RunCancelled, save_policy

log = logging.getLogger("beamtune.jobs")
LIVE = LIVE_STATUSES  # a claimed run whose job is alive (paused: the safety layer waits for the beam)

_ENGINES: dict[str, Engine] = {}
_ENGINES_GUARD = threading.Lock()


def engine_for(url: str) -> Engine:
    """One engine (connection pool) per database per process."""
    with _ENGINES_GUARD:
        if url not in _ENGINES:
            _ENGINES[url] = make_engine(url)
        return _ENGINES[url]


def worker_name() -> str:
    return f"{socket.gethostname()}:{os.getpid()}:{threading.current_thread().name}"


# -- liveness ----------------------------------------------------------------------------------
class Heartbeat:
    """A thread that writes heartbeat and latest progress to the run row and renews the machine lock.

    The first renewal that fails (Redis gone, or its key lost in a restart) or a beat that finds
    the run no longer ours (reaped) marks the lease lost: the run writes nothing more."""

    def __init__(self, sessions: sessionmaker[Session], run_id: int, settings: Settings) -> None:
        self.sessions, self.run_id, self.period = sessions, run_id, settings.heartbeat_s
        self.progress: dict[str, Any] = {}
        self.lock: MachineLock | None = None
        self.claim: tuple[str, int] | None = None  # (worker, attempt) of this job's claim of the run
        self.lost_reason: str | None = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"heartbeat-{run_id}", daemon=True)

    @property
    def lost(self) -> bool:
        return self.lost_reason is not None

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        with contextlib.suppress(Exception):  # a last beat; the job's end writes the row anyway
            self.beat()

    def beat(self) -> None:
        if self.lock is not None and self.lost_reason is None:
            try:
                renewed = self.lock.renew()
            except Exception as exc:
                renewed, why = False, f"{type(exc).__name__}: {str(exc).splitlines()[0] if str(exc) else ''}"
            else:
                why = "the lock had expired or belongs to another run"
            if not renewed:
                self.lost_reason = f"the machine lease could not be renewed ({why})"
        with self.sessions() as session:
            result = session.execute(
                update(Run).where(Run.id == self.run_id, Run.status.in_(LIVE), *self._mine())
                .values(heartbeat_at=utcnow(), progress=dict(self.progress))
            )
            session.commit()
        if result.rowcount == 0 and self.lost_reason is None:  # type: ignore[attr-defined]
            self.lost_reason = "the run was taken from this worker (its heartbeat lapsed and it was reaped)"

    def _mine(self) -> tuple[Any, ...]:
        if self.claim is None:
            return ()
        worker, attempt = self.claim
        return (Run.worker == worker, Run.attempts == attempt)

    def _loop(self) -> None:
        while not self._stop.wait(self.period):
            try:
                self.beat()
            except Exception:  # a database hiccup must not kill the job; the next beat retries
                traceback.print_exc()


FINISH_RETRY_S = 120.0  # how long a job waits for the database to take its run's end

# when a reap of each database last failed (monotonic): the database was away, and so were the beats
_reap_failed_at: dict[str, float] = {}


def reap_stale_runs(sessions: sessionmaker[Session], stale_after_s: float, now: dt.datetime | None = None) -> list[int]:
    """Mark running runs whose heartbeat stopped as failed: their worker died (kill -9, host loss).

    For `stale_after_s` after a reap in this process found the database away, a missed beat proves nothing
    (no worker could write one): runs are reaped again once the living have had that long to beat."""
    bind = sessions.kw.get("bind")
    database = str(bind.url) if bind is not None else ""
    try:
        return _reap(sessions, stale_after_s, now or utcnow(), _reap_failed_at.get(database))
    except DBAPIError:
        _reap_failed_at[database] = time.monotonic()
        raise


def _reap(sessions: sessionmaker[Session], stale_after_s: float, now: dt.datetime, failed_at: float | None
          ) -> list[int]:
    cutoff = now - dt.timedelta(seconds=stale_after_s)
    if failed_at is not None and time.monotonic() - failed_at < stale_after_s:
        cutoff = dt.datetime.min.replace(tzinfo=dt.UTC)  # nothing is stale yet
    with sessions() as session:
        # FOR NO KEY UPDATE (key_share): a frozen worker's uncommitted audit or transition row holds a
        # foreign-key lock (FOR KEY SHARE) on its run row, which FOR UPDATE would skip while it sleeps.
        stale = session.scalars(
            select(Run).where(
                Run.status.in_(LIVE),
                or_(Run.heartbeat_at < cutoff, (Run.heartbeat_at.is_(None)) & (Run.started_at < cutoff)),
            ).with_for_update(skip_locked=True, key_share=True)
        ).all()
        for run in stale:
            run.status = RunStatus.FAILED
            run.finished_at = now
            last = run.heartbeat_at.isoformat() if run.heartbeat_at else "never"
            run.error = (
                f"worker {run.worker} stopped sending heartbeats (last at {last}); presumed dead. "
                "Recorded transitions and checkpoints are kept; POST /runs/{id}/resume continues a training."
            )
        # a run its own process waits to claim (`correct --local`) keeps its place only while that process lives
        waiting = session.scalars(select(Run).where(
            Run.status == RunStatus.QUEUED, Run.kind == "correct",
            or_(Run.heartbeat_at < cutoff, (Run.heartbeat_at.is_(None)) & (Run.queued_at < cutoff)),
        ).with_for_update(skip_locked=True, key_share=True)).all()
        abandoned = [run for run in waiting if run_by(run) is not None]
        for run in abandoned:
            run.status, run.finished_at = RunStatus.FAILED, now
            run.error = (f"{run_by(run)}, which was to run it, stopped waiting for its turn (no sign of it since "
                         f"{(run.heartbeat_at or run.queued_at).isoformat()}); nothing was written")
        session.commit()
        return [run.id for run in [*stale, *abandoned]]


# -- the job -----------------------------------------------------------------------------------
class Handler(Protocol):
    """Does a run's work between claim and finish; returns the run's metrics."""

    name: ClassVar[str]

    def handle(self, job: RunJob, run: Run) -> dict[str, Any]: ...


HandlerChooser = Callable[[Run, "RunJob"], Handler]


class RunJob:
    """The lifecycle of one attempt at one run; the handler of its kind does the work in between."""

    def __init__(self, run_id: int, engine: Engine, settings: Settings) -> None:
        self.run_id, self.engine, self.settings = run_id, engine, settings
        self.sessions = make_sessionmaker(engine)
        self.heartbeat = Heartbeat(self.sessions, run_id, settings)
        self.agent: Agent[Any] | None = None  # what `checkpoint` saves (training handlers set it)
        self.steps_offset = 0  # steps of the run done before this attempt (a resume)
        self.machine_steps = 0  # real steps this attempt sent to the machine (all kinds)
        self.recorders: list[Recorder] = []
        self.guards: list[SqlWriteGuard] = []
        self.token: int | None = None  # the machine's fencing token while this job holds it
        self._lent_lock: MachineLock | None = None  # the lock while a pre-empting correction has the machine
        self.claimed_at = utcnow()  # when this attempt claimed the run (`adopt`)
        self.handler_for: HandlerChooser | None = None  # what `execute` was given (`run_here` runs others with it)

    # state helpers
    @property
    def progress(self) -> dict[str, Any]:
        return self.heartbeat.progress

    @property
    def lease_lost(self) -> bool:
        return self.heartbeat.lost

    def run(self) -> Run:
        with self.sessions() as session:
            return session.get_one(Run, self.run_id)

    def cancel_requested(self) -> bool:
        with self.sessions() as session:
            return bool(session.scalar(select(Run.cancel_requested).where(Run.id == self.run_id)))

    def should_stop(self) -> bool:
        """Cancelled, or the lease is gone: a handler's loop ends before its next step."""
        return self.heartbeat.lost or self.cancel_requested()

    def interruptible(self, agent: Agent[Any]) -> None:
        """The agent's long computations (model fits, controller training) report their phase to the run row
        and stop within agents.base.INTERRUPT_CHECK_S of a cancel, not at their end."""
        def hook(phase: str) -> bool:
            self.set_progress(phase=phase)
            return self.heartbeat.lost or self.cancel_requested()

        agent.interrupt_hook = hook

    def check_lease(self) -> None:
        if self.heartbeat.lost:
            raise LeaseLost(f"run stopped: {self.heartbeat.lost_reason}")

    def set_progress(self, **values: Any) -> None:
        """Latest progress, written to the run row by the heartbeat thread (every `heartbeat_s`)."""
        self.heartbeat.progress = {**self.heartbeat.progress, **values, "updated_at": utcnow().isoformat()}

    def recorded_steps(self, run_id: int | None = None) -> int:
        with self.sessions() as session:
            return int(session.scalar(select(func.count()).where(TransitionRow.run_id == (run_id or self.run_id)))
                       or 0)

    def adopt(self, claim: Claim) -> None:
        """This job's claim of the run (service.runs.line.claim_turn made it): what its beats and its end
        must still match, so a reaped attempt never writes over a later one."""
        self.heartbeat.claim = (claim.worker, claim.attempt)
        self.claimed_at = utcnow()

    def leave_as_found(self, run: Run, env: Recorder) -> None:
        """A verification's or training's end: the machine back where this attempt found it (the safety
        layer's `on_end`), unless the audit log shows another writer on it since (a fault, another run)."""
        with self.sessions() as session:
            other = session.execute(select(AuditEvent.run_id, AuditEvent.event).where(
                AuditEvent.machine == run.machine, AuditEvent.time >= self.claimed_at, AuditEvent.new_raw.is_not(None),
                or_(AuditEvent.run_id.is_(None), AuditEvent.run_id != run.id)).limit(1)).first()
        moved_by = None if other is None else (
            f"run {other.run_id} wrote the machine since" if other.run_id is not None else f"a {other.event} since")
        env.machine.leave_as_found(moved_by)

    def finish(self, status: RunStatus, error: str | None = None, **values: Any) -> None:
        """End this job's claim of the run, waiting out a database that does not answer (up to
        FINISH_RETRY_S): the run's end is written by the job that knows it, not guessed later by the reaper."""
        delay, deadline = 0.5, time.monotonic() + FINISH_RETRY_S
        while True:
            try:
                self._finish(status, error, **values)
                return
            except DBAPIError as exc:
                if time.monotonic() + delay > deadline:
                    raise
                log.warning("run %s: could not write its end (%s): the database is away; again in %.1f s",
                            self.run_id, type(exc).__name__, delay)
                time.sleep(delay)
                delay = min(2 * delay, 5.0)

    def _finish(self, status: RunStatus, error: str | None = None, **values: Any) -> None:
        """A fenced-out job whose run was already reaped adds its reason to the reaper's; it never
        overwrites a later attempt's state."""
        worker, attempt = self.heartbeat.claim or (None, None)
        mine = (Run.worker == worker, Run.attempts == attempt)
        with self.sessions() as session:
            ended = session.execute(
                update(Run).where(Run.id == self.run_id, Run.status.in_(LIVE), *mine).values(
                    status=status, error=error, finished_at=utcnow(), progress=dict(self.heartbeat.progress), **values
                )
            ).rowcount  # type: ignore[attr-defined]
            if not ended and status == RunStatus.FAILED and error:
                reaped = session.get(Run, self.run_id)
                if reaped is not None and reaped.status == RunStatus.FAILED and (reaped.worker, reaped.attempts) == (
                        worker, attempt) and "woke up" not in (reaped.error or ""):
                    reaped.error = f"{reaped.error or ''} The job woke up after it was reaped: {error}".strip()
            session.commit()

    def execute(self, claim: Claim, handler_for: HandlerChooser) -> str:
        """Take the machine the claim gave this run, let the handler `handler_for` picks do the work, finish."""
        self.handler_for = handler_for
        self.adopt(claim)
        run = self.run()
        lock: MachineLock | None = None
        try:
            with self.heartbeat:
                if uses_machine(run):
                    lock = self._machine_lock(run)
                    # the line gave this run the machine: the lock is free, or a pre-empted training's until its
                    # next step, or a stale holder's until its lease runs out
                    self.set_progress(phase="waiting for the machine")
                    lock.acquire(self.cancel_requested)
                    self.heartbeat.lock = lock
                    self.token = self._claim_token(run)
                self.set_progress(phase="running")
                handler = handler_for(run, self)
                self.set_progress(handler=handler.name)
                metrics = handler.handle(self, run)
                status = RunStatus.CANCELLED if self.cancel_requested() else final_status(run, metrics)
                self.set_progress(phase="done")
            self.check_lease()
            self.finish(status, metrics=metrics)
            return status
        except FencedOut as exc:  # incl. a lost lease: hands off, no policy, no restore (the safety layer held)
            self.finish(RunStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
            return RunStatus.FAILED
        except Interrupted as exc:  # the agent's long computation stopped for a cancel, or for the lost lease
            if self.heartbeat.lost:
                self.finish(RunStatus.FAILED, error=f"LeaseLost: run stopped: {self.heartbeat.lost_reason}")
                return RunStatus.FAILED
            self.set_progress(stopped_in=str(exc))
            self._last_checkpoint(run)
            self.finish(RunStatus.CANCELLED, error=None, metrics=self._stopped_metrics())
            return RunStatus.CANCELLED
        except (RunCancelled, InterruptedError):
            self._last_checkpoint(run)
            self.finish(RunStatus.CANCELLED, error=None, metrics=self._stopped_metrics())
            return RunStatus.CANCELLED
        except Exception as exc:
            traceback.print_exc()
            self._last_checkpoint(run)
            self.finish(RunStatus.FAILED, error=f"{type(exc).__name__}: {exc}", metrics=self._stopped_metrics())
            return RunStatus.FAILED
        finally:
            for recorder in self.recorders:
                recorder.release()
            for guard in self.guards:
                guard.close()
            if lock is not None:
                lock.release()

    def _claim_token(self, run: Run) -> int:
        """The machine's next fencing token; waits while a paused old holder is inside a write."""
        while True:
            token = claim_machine(self.engine, run.machine, run.id, worker_name())
            if token is not None:
                return token
            if self.cancel_requested():
                raise InterruptedError("stopped while waiting for the machine")
            self.check_lease()

    def _machine_lock(self, run: Run) -> MachineLock:
        if self.settings.redis_url:
            client = redis_client(self.settings.redis_url)
            return RedisMachineLock(client, self.settings.queue_prefix, run.machine, run.id, self.settings.lock_lease_s)
        return LocalMachineLock(run.machine, run.id)

    # machine access
    def machine_config(self, run: Run) -> AnyMachineConfig:
        return get_machine_config(run.machine, self.settings.machines)

    def machine_env(self, run: Run) -> Recorder:
        """The machine as this run may drive it: every write checked against the run's fencing token
        and audited in the same transaction, every real step recorded before the next one (the env is
        wrapped in the `Recorder`; step and reset through it)."""
        if self.token is None:
            raise FencedOut(f"run {run.id} holds no fencing token for machine '{run.machine}'")
        env = make_shared_env(self.machine_config(run), self.engine, self.settings.durable_commits)
        guard = SqlWriteGuard(self.engine, run.machine, run.id, self.token, run.created_by,
                              lambda: self.heartbeat.lost_reason)
        self.guards.append(guard)
        env.machine.write_guard = guard  # every write: token check and audit row, just before the backend
        env.machine.state_listeners.append(self._on_safety_state)
        recorder = Recorder(env, self.sessions, run.id, run.machine, on_step=self._on_machine_step,
                            durable=self.settings.durable_commits)
        self.recorders.append(recorder)
        return recorder

    @property
    def worker(self) -> str:
        """The worker (host, process, thread) that claimed this run."""
        return self.heartbeat.claim[0] if self.heartbeat.claim else worker_name()

    def run_here(self, claim: Claim) -> str:
        """Run another claimed run to its end in this job's thread: a correction that pre-empts this training
        when no other worker is free to take it (service.runs.preemption). Its own job: its own heartbeat,
        lock, fencing token and end; its final status."""
        assert self.handler_for is not None, "run_here is for a job that is executing"
        return run_claimed(claim, self.engine, self.settings, self.handler_for)

    # lending the machine (service.runs.preemption): give it up whole, then take it back
    def release_machine(self) -> None:
        """Stop renewing and release the machine lock; the fencing token stays until another run claims it."""
        lock, self.heartbeat.lock = self.heartbeat.lock, None
        if lock is not None:
            lock.release()
        self._lent_lock = lock

    def take_machine_back(self, run: Run) -> None:
        """The lock again (even if cancelled meanwhile: the run may still restore), a new fencing token for
        every guard, and the setting the machine was left at as this run's own."""
        lock, self._lent_lock = self._lent_lock, None
        if lock is not None:
            lock.acquire(lambda: False)  # the paused run kept its place: nothing else was claimed
            self.heartbeat.lock = lock
        self.token = self._claim_token(run)
        for guard in self.guards:
            guard.token = self.token
        for recorder in self.recorders:
            recorder.machine.adopt_current()

    def set_status(self, status: RunStatus, where: RunStatus) -> None:
        """`status` if the row is at `where` now, with the latest progress (the page shows a pause at once)."""
        self._set_status(status, where)

    def _set_status(self, status: RunStatus, where: RunStatus) -> None:
        with self.sessions() as session:
            session.execute(update(Run).where(Run.id == self.run_id, Run.status == where).values(
                progress=dict(self.heartbeat.progress), heartbeat_at=utcnow(), status=status))
            session.commit()

    def _on_safety_state(self, state: str, reason: str | None) -> None:
        """The safety layer paused the run (beam off) or resumed it: the run row says so at once."""
        if state == "paused":
            self.set_progress(phase="paused", paused_reason=reason)
            self._set_status(RunStatus.PAUSED, RunStatus.RUNNING)
        elif state == "running":
            self.set_progress(phase="running", paused_reason=None)
            self._set_status(RunStatus.RUNNING, RunStatus.PAUSED)
        # aborted / finished: the exception or the job's end says it

    def safety_report(self, env: Recorder) -> dict[str, Any]:
        """The safety layer's counters (writes, clipped requests, pauses, stale read-backs) for the metrics."""
        report = env.machine.report()
        self.set_progress(readback_stale=report["readback"]["stale"], readback_checks=report["readback"]["checks"])
        return report

    def _on_machine_step(self, info: dict[str, Any]) -> None:
        self.machine_steps += 1
        self.set_progress(intensity=float(info["intensity"]), machine_steps=self.machine_steps)
        if self.heartbeat.lost:
            raise LeaseLost(f"run stopped before its next write: {self.heartbeat.lost_reason}")

    def _stopped_metrics(self) -> dict[str, Any]:
        """What a run that stopped early left on the machine: its safety layer's report (where the abort's
        restore went, `run.restored_to`, or why it failed, `run.restore_error`), beside the metrics so far."""
        metrics: dict[str, Any] = {}
        with contextlib.suppress(Exception):  # a report is for the operator; it never hides the run's end
            metrics = dict(self.run().metrics or {})
        if self.recorders:
            with contextlib.suppress(Exception):
                metrics["safety"] = self.recorders[-1].machine.report()
        return metrics

    def _last_checkpoint(self, run: Run) -> None:
        """The weights of a run that stops early, if the database takes them: its end is written either way."""
        try:
            self.checkpoint(run, "checkpoint")
        except DBAPIError as exc:
            log.warning("run %s: its last checkpoint was not stored (%s)", self.run_id, type(exc).__name__)

    def checkpoint(self, run: Run, kind: str, metrics: dict[str, Any] | None = None) -> int | None:
        """Store the agent's weights as a policy of the run (`checkpoint` or `final`); its id."""
        if run.kind != "train" or self.agent is None or self.heartbeat.lost:
            return None  # a run that lost its lease saves nothing: another run may own the machine now
        try:
            weights = self.agent.save()
        except Exception:
            traceback.print_exc()
            return None
        steps = int(self.heartbeat.progress.get("steps", self.steps_offset))
        with self.sessions() as session:
            policy = save_policy(session, machine=run.machine, algorithm=run.algorithm, weights=weights, run_id=run.id,
                                 kind=kind, steps=steps, metrics=metrics or {})
            session.execute(update(Run).where(Run.id == run.id).values(result_policy_id=policy.id))
            session.commit()
            return policy.id


def run_claimed(claim: Claim, engine: Engine, settings: Settings, handler_for: HandlerChooser) -> str:
    """The lifecycle of a claimed run, with its log context; its final status."""
    job = RunJob(claim.run_id, engine, settings)
    with job.sessions() as session:
        row = session.get(Run, claim.run_id)
        machine, kind = (row.machine, row.kind) if row is not None else (None, None)
    with job_context(claim.run_id, machine):
        log.info("run started", extra={"kind": kind, "worker": claim.worker})
        status = job.execute(claim, handler_for)
        log.info("run ended: %s", status, extra={"kind": kind, "status": status})
        return status


def final_status(run: Run, metrics: dict[str, Any]) -> RunStatus:
    """Did a clean run do what it was asked? A correction: reach the target (confirmed); a
    verification: meet its target success rate; a training: pass its closing verification
    (without one, use its whole budget; on a dataset, where no verification on the machine can
    follow, the budget used is `not_verified`: an untried policy is not a success)."""
    if run.kind == "correct":
        reached = bool(metrics.get("success"))
    elif run.kind == "verify":
        reached = float(metrics["success_rate"]) >= float(metrics["target"]) and "stopped_early" not in metrics
    else:
        verification = metrics.get("verification")
        if verification is not None:
            reached = float(verification["success_rate"]) >= float(verification["target"])
        else:
            reached = int(metrics.get("steps", 0)) >= run.budget
            if reached and run.dataset_id is not None:
                return RunStatus.NOT_VERIFIED
    return RunStatus.SUCCEEDED if reached else RunStatus.NOT_REACHED
