"""Job functions: everything a worker does, given only a run id (the parameters live in SQL).

`execute_run(run_id)` is what RQ calls on a worker and what embedded mode calls in a
thread of the API process: the same code either way. A job claims its run, keeps a
heartbeat (and its progress) in the run row, holds the machine lock and the machine's
fencing token while it drives a machine (every write is checked against the token, see
service.fencing), records every real transition through the replay store, checkpoints the
agent, and ends the run as succeeded (it did what it was asked), not_reached (a clean run
that missed its target), failed (with the reason) or cancelled. A run that lost its lease
or was fenced out writes nothing more, restores nothing and saves no policy.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import logging
import os
import socket
import threading
import traceback
from collections.abc import Callable
from typing import Any, Protocol

from sqlalchemy import Engine, func, or_, select, update
from sqlalchemy.orm import Session, sessionmaker

from agents.base import Agent, Policy, Progress
from agents.data import Transitions
from agents.evaluation import FINAL_SEED, evaluate
from agents.registry import load_agent, make_agent
from machine_interface.config import get_machine_config, make_env
from machine_interface.env import MachineEnv
from machine_interface.errors import FencedOut
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import ACTIVE_STATUSES, LIVE_STATUSES, Run, RunStatus, TransitionRow, utcnow
from service.db.models import Policy as PolicyRow
from service.fencing import LeaseLost, SqlWriteGuard, claim_machine
from service.locks import LocalMachineLock, MachineLock, RedisMachineLock, redis_client
from service.logs import job_context
from service.settings import Settings, get_settings
from service.store import Recorder, RunCancelled, active_policy, load_transitions, save_policy

log = logging.getLogger("beamtune.jobs")
DEFAULT_CHECKPOINT_EVERY = 100  # real steps between stored checkpoints of a training run
DEFAULT_TRAIN_VERIFY_EPISODES = 20  # a training ends with this verification on the machine (0: none)
DEFAULT_TARGET_SUCCESS_RATE = 1.0  # the paper's rule: every verification episode succeeds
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


def uses_machine(run: Run) -> bool:
    """Offline training (on a dataset) is the only kind that leaves the machine alone."""
    return not (run.kind == "train" and run.dataset_id is not None)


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


def reap_stale_runs(sessions: sessionmaker[Session], stale_after_s: float, now: dt.datetime | None = None) -> list[int]:
    """Mark running runs whose heartbeat stopped as failed: their worker died (kill -9, host loss)."""
    now = now or utcnow()
    cutoff = now - dt.timedelta(seconds=stale_after_s)
    with sessions() as session:
        stale = session.scalars(
            select(Run).where(
                Run.status.in_(LIVE),
                or_(Run.heartbeat_at < cutoff, (Run.heartbeat_at.is_(None)) & (Run.started_at < cutoff)),
            ).with_for_update(skip_locked=True)
        ).all()
        for run in stale:
            run.status = RunStatus.FAILED
            run.finished_at = now
            last = run.heartbeat_at.isoformat() if run.heartbeat_at else "never"
            run.error = (
                f"worker {run.worker} stopped sending heartbeats (last at {last}); presumed dead. "
                "Recorded transitions and checkpoints are kept; POST /runs/{id}/resume continues a training."
            )
        session.commit()
        return [run.id for run in stale]


# -- the job -----------------------------------------------------------------------------------
def execute_run(run_id: int, database_url: str | None = None, settings: Settings | None = None) -> str:
    """Run one run to its end; returns its final status. RQ and embedded mode both call this.

    RQ workers read their settings from the environment; embedded mode passes the API's own
    (so a machines file given to the app is the one its jobs drive)."""
    settings = settings or get_settings()
    if database_url:
        settings = settings.model_copy(update={"database_url": database_url})
    engine = engine_for(settings.database_url)
    job = RunJob(run_id, engine, settings)
    with job.sessions() as session:
        row = session.get(Run, run_id)
        machine, kind = (row.machine, row.kind) if row is not None else (None, None)
    with job_context(run_id, machine):
        log.info("run started", extra={"kind": kind, "worker": worker_name()})
        status = job.execute()
        log.info("run ended: %s", status, extra={"kind": kind, "status": status})
        return status


class RunJob:
    def __init__(self, run_id: int, engine: Engine, settings: Settings) -> None:
        self.run_id, self.engine, self.settings = run_id, engine, settings
        self.sessions = make_sessionmaker(engine)
        self.heartbeat = Heartbeat(self.sessions, run_id, settings)
        self.agent: Agent | None = None
        self.steps_offset = 0
        self.machine_steps = 0  # real steps this attempt sent to the machine (all kinds)
        self.recorders: list[Recorder] = []
        self.guards: list[SqlWriteGuard] = []
        self.token: int | None = None  # the machine's fencing token while this job holds it

    # state helpers
    def run(self) -> Run:
        with self.sessions() as session:
            return session.get_one(Run, self.run_id)

    def cancel_requested(self) -> bool:
        with self.sessions() as session:
            return bool(session.scalar(select(Run.cancel_requested).where(Run.id == self.run_id)))

    def set_progress(self, **values: Any) -> None:
        """Latest progress, written to the run row by the heartbeat thread (every `heartbeat_s`)."""
        self.heartbeat.progress = {**self.heartbeat.progress, **values, "updated_at": utcnow().isoformat()}

    def claim(self) -> bool:
        me = worker_name()
        with self.sessions() as session:
            result = session.execute(
                update(Run).where(Run.id == self.run_id, Run.status == RunStatus.QUEUED).values(
                    status=RunStatus.RUNNING, worker=me, started_at=utcnow(), heartbeat_at=utcnow(),
                    attempts=Run.attempts + 1, error=None, finished_at=None,
                )
            )
            session.commit()
            if not result.rowcount:  # type: ignore[attr-defined]
                return False
            attempt = session.scalar(select(Run.attempts).where(Run.id == self.run_id))
        self.heartbeat.claim = (me, int(attempt or 0))
        return True

    def finish(self, status: RunStatus, error: str | None = None, **values: Any) -> None:
        """End this job's claim of the run. A fenced-out job whose run was already reaped adds its
        reason to the reaper's; it never overwrites a later attempt's state."""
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

    def execute(self) -> str:
        if not self.claim():
            return self.run().status  # cancelled while queued, or another worker has it
        run = self.run()
        lock: MachineLock | None = None
        try:
            with self.heartbeat:
                if uses_machine(run):
                    lock = self._machine_lock(run)
                    self.set_progress(phase="waiting for the machine")
                    lock.acquire(self.cancel_requested, lambda: self._my_turn(run))
                    self.heartbeat.lock = lock
                    self.token = self._claim_token(run)
                self.set_progress(phase="running")
                metrics = {"train": self._train, "verify": self._verify, "correct": self._correct}[run.kind](run)
                status = RunStatus.CANCELLED if self.cancel_requested() else outcome(run, metrics)
                self.set_progress(phase="done")
            if self.heartbeat.lost:
                raise LeaseLost(f"run stopped: {self.heartbeat.lost_reason}")
            self.finish(status, metrics=metrics)
            return status
        except FencedOut as exc:  # incl. a lost lease: hands off, no policy, no restore (the safety layer held)
            self.finish(RunStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
            return RunStatus.FAILED
        except (RunCancelled, InterruptedError):
            self._checkpoint(run, "checkpoint")
            self.finish(RunStatus.CANCELLED, error=None)
            return RunStatus.CANCELLED
        except Exception as exc:
            traceback.print_exc()
            self._checkpoint(run, "checkpoint")
            self.finish(RunStatus.FAILED, error=f"{type(exc).__name__}: {exc}")
            return RunStatus.FAILED
        finally:
            for recorder in self.recorders:
                recorder.uninstall()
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
            if self.heartbeat.lost:
                raise LeaseLost(f"run stopped: {self.heartbeat.lost_reason}")

    def _machine_lock(self, run: Run) -> MachineLock:
        if self.settings.redis_url:
            client = redis_client(self.settings.redis_url)
            return RedisMachineLock(client, self.settings.queue_prefix, run.machine, run.id, self.settings.lock_lease_s)
        return LocalMachineLock(run.machine, run.id)

    def _my_turn(self, run: Run) -> bool:
        """No earlier machine run of this machine is still queued or running (creation order, across workers)."""
        with self.sessions() as session:
            earlier = session.scalars(
                select(Run).where(Run.machine == run.machine, Run.id < run.id, Run.status.in_(ACTIVE_STATUSES))
            ).all()
        return not any(uses_machine(other) for other in earlier)

    # machine access
    def _env(self, run: Run) -> tuple[MachineEnv, Recorder]:
        config = get_machine_config(run.machine, self.settings.machines)
        env = make_env(config)
        if self.token is None:
            raise FencedOut(f"run {run.id} holds no fencing token for machine '{run.machine}'")
        guard = SqlWriteGuard(self.engine, run.machine, run.id, self.token, run.created_by,
                              lambda: self.heartbeat.lost_reason)
        self.guards.append(guard)
        env.machine.write_guard = guard  # every write: token check and audit row, just before the backend
        env.machine.state_listeners.append(self._on_safety_state)
        recorder = Recorder(env, self.sessions, run.id, run.machine, on_step=self._on_machine_step,
                            durable=self.settings.durable_commits)
        self.recorders.append(recorder)
        return env, recorder

    def _on_safety_state(self, state: str, reason: str | None) -> None:
        """The safety layer paused the run (beam off) or resumed it: the run row says so at once."""
        if state == "paused":
            self.set_progress(phase="paused", paused_reason=reason)
            values, where = {"status": RunStatus.PAUSED}, RunStatus.RUNNING
        elif state == "running":
            self.set_progress(phase="running", paused_reason=None)
            values, where = {"status": RunStatus.RUNNING}, RunStatus.PAUSED
        else:
            return  # aborted / finished: the exception or the job's end says it
        with self.sessions() as session:
            session.execute(update(Run).where(Run.id == self.run_id, Run.status == where).values(
                progress=dict(self.heartbeat.progress), heartbeat_at=utcnow(), **values))
            session.commit()

    def _safety_report(self, env: MachineEnv) -> dict[str, Any]:
        """The safety layer's counters (writes, clipped requests, pauses, stale read-backs) for the metrics."""
        report = env.machine.report()
        self.set_progress(readback_stale=report["readback"]["stale"], readback_checks=report["readback"]["checks"])
        return report

    def _on_machine_step(self, info: dict[str, Any]) -> None:
        self.machine_steps += 1
        self.set_progress(intensity=float(info["intensity"]), machine_steps=self.machine_steps)
        if self.heartbeat.lost:
            raise LeaseLost(f"run stopped before its next write: {self.heartbeat.lost_reason}")

    def _checkpoint(self, run: Run, kind: str, metrics: dict[str, Any] | None = None) -> int | None:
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

    # kinds
    def _train(self, run: Run) -> dict[str, Any]:
        checkpoint_every = int(run.options.get("checkpoint_every", DEFAULT_CHECKPOINT_EVERY))
        with self.sessions() as session:
            last_ckpt = session.scalar(
                select(PolicyRow).where(PolicyRow.run_id == run.id).order_by(PolicyRow.id.desc()).limit(1)
            )
            done = session.scalar(select(func.count()).where(TransitionRow.run_id == run.id)) or 0
        if last_ckpt is not None:
            self.agent = load_agent(run.algorithm, last_ckpt.weights)
        else:
            self.agent = make_agent(run.algorithm, run.params, seed=run.options.get("seed"))
        agent = self.agent
        offline = run.dataset_id is not None
        # A training on the machine ends with a verification there; it decides succeeded / not_reached.
        verify_episodes = 0 if offline else int(run.options.get("verify_episodes", DEFAULT_TRAIN_VERIFY_EPISODES))
        target = float(run.options.get("target_success_rate", DEFAULT_TARGET_SUCCESS_RATE))
        verification: dict[str, Any] | None = None
        # Online: the machine's env. Offline: the same env only tells the agent its spaces (nothing is written).
        env, _ = self._env(run) if not offline else (make_env(get_machine_config(run.machine, self.settings.machines)),
                                                     None)
        try:
            agent.setup(env.observation_space, env.action_space)
            if offline:
                self.steps_offset = last_ckpt.steps if last_ckpt else 0
            else:
                self.steps_offset = int(done)
                # transitions recorded after the last checkpoint (all, without one) go back into the agent's buffer
                since = last_ckpt.steps if last_ckpt else 0
                if done > since:
                    agent.add_transitions(self._run_tail(run.id, since))
                if run.options.get("use_stored_data") and last_ckpt is None and done == 0:
                    # scheduled re-training: start from everything the machine has recorded, then add fresh steps
                    stored = load_transitions(self.engine, machine=run.machine, source="real", learnable_only=True)
                    if len(stored):
                        agent.add_transitions(stored)
                    self.set_progress(stored_transitions=len(stored))
            remaining = max(0, run.budget - self.steps_offset)
            episodes_offset = int(run.progress.get("episodes", 0)) if self.steps_offset else 0

            def callback(agent: Policy, progress: Progress) -> bool:
                steps = self.steps_offset + progress.steps
                self.set_progress(
                    steps=steps, budget=run.budget, episodes=episodes_offset + progress.episodes,
                    last_reward=float(progress.last_reward), **{k: float(v) for k, v in progress.metrics.items()},
                )
                if checkpoint_every and steps % checkpoint_every == 0 and steps < run.budget:
                    self._checkpoint(run, "checkpoint")
                return not self.cancel_requested() and not self.heartbeat.lost

            self.set_progress(steps=self.steps_offset, budget=run.budget)
            if offline:
                # a resumed offline run's checkpoint holds the dataset already: it trains on what it holds
                data = (load_transitions(self.engine, dataset_ids=[run.dataset_id])  # type: ignore[list-item]
                        if last_ckpt is None else Transitions.empty(len(env.window.reference),
                                                                    len(env.window.reference)))
                agent.learn_offline(data, remaining, callback)
            else:
                # failure or cancel inside the run applies the machine's on_abort (default: back to the start)
                with env.machine.run():
                    if remaining:
                        agent.learn(env, remaining, callback)
                    if self.cancel_requested():
                        env.machine.abort("cancelled on request")
                    elif verify_episodes and not self.heartbeat.lost:
                        self.set_progress(phase="verifying", verify_episodes=verify_episodes)
                        verification = evaluate(agent, env, n_episodes=verify_episodes, seed=FINAL_SEED).summary()
                        verification = {**verification, "n_episodes": verify_episodes, "target": target}
                        self.set_progress(verification_success_rate=verification["success_rate"])
            safety = None if offline else self._safety_report(env)
        finally:
            env.machine.close()
        if self.heartbeat.lost:
            raise LeaseLost(f"run stopped: {self.heartbeat.lost_reason}")
        cancelled = self.cancel_requested()
        policy_id = self._checkpoint(run, "checkpoint" if cancelled else "final",
                                     {"verification": {**verification, "run_id": run.id}} if verification else None)
        metrics: dict[str, Any] = {"steps": int(self.heartbeat.progress.get("steps", self.steps_offset)),
                                   "policy_id": policy_id}
        if verification is not None:
            metrics["verification"] = verification
        if safety is not None:
            metrics["safety"] = safety
        return metrics

    def _run_tail(self, run_id: int, skip: int) -> Transitions:
        """The run's learnable transitions after its first `skip` (those the checkpoint already holds)."""
        last_id = None
        if skip:
            with self.sessions() as session:
                last_id = session.scalar(
                    select(TransitionRow.id).where(TransitionRow.run_id == run_id).order_by(TransitionRow.id)
                    .offset(skip - 1).limit(1)
                )
        return load_transitions(self.engine, run_ids=[run_id], learnable_only=True, after_id=last_id)

    def _policy_for(self, run: Run) -> tuple[PolicyRow, Agent]:
        with self.sessions() as session:
            row = session.get(PolicyRow, run.policy_id) if run.policy_id else active_policy(session, run.machine)
        if row is None:
            raise ValueError(f"machine '{run.machine}' has no active policy; give a policy id")
        return row, load_agent(row.algorithm, row.weights)

    def _verify(self, run: Run) -> dict[str, Any]:
        row, agent = self._policy_for(run)
        env, _ = self._env(run)
        episodes = int(run.budget or 20)
        self.set_progress(policy_id=row.id, episodes=episodes)
        try:
            with env.machine.run():
                result = evaluate(agent, env, n_episodes=episodes, seed=int(run.options.get("seed", FINAL_SEED)))
            safety = self._safety_report(env)
        finally:
            env.machine.close()
        summary: dict[str, Any] = dict(result.summary())
        summary.update(policy_id=row.id, n_episodes=episodes,
                       target=float(run.options.get("target_success_rate", DEFAULT_TARGET_SUCCESS_RATE)))
        with self.sessions() as session:
            policy = session.get_one(PolicyRow, row.id)
            policy.metrics = {**policy.metrics, "verification": {**summary, "run_id": run.id}}
            session.commit()
        self.set_progress(success_rate=summary["success_rate"], mean_episode_length=summary["mean_episode_length"])
        return {**summary, "safety": safety}

    def _correct(self, run: Run) -> dict[str, Any]:
        from agents.optimizers import correct_with_optimizer, correct_with_policy

        env, _ = self._env(run)
        max_steps = int(run.budget or 100)
        seed = run.options.get("seed")
        try:
            config = get_machine_config(run.machine, self.settings.machines)
            if config.backend.startswith("fermi"):
                # A simulator has no history: put it at a seeded random setting, as if it had drifted.
                env.reset(seed=int(seed or 0))
            # Both run inside `env.machine.run()` (agents.optimizers): cancel or failure applies on_abort.
            if run.algorithm == "policy":
                _, agent = self._policy_for(run)
                result = correct_with_policy(env, agent, max_steps=max_steps)
            else:
                result = correct_with_optimizer(env, run.algorithm, max_evals=max_steps, seed=seed)
            safety = self._safety_report(env)
        finally:
            env.machine.close()
        data = result.to_dict()
        data["safety"] = safety
        data["trace"] = [{"step": s["step"], "state": s["state"], "intensity": s["intensity"]} for s in data["trace"]]
        return data


def outcome(run: Run, metrics: dict[str, Any]) -> RunStatus:
    """Did a clean run do what it was asked? A correction: reach the target (confirmed); a
    verification: meet its target success rate; a training: pass its closing verification
    (without one, use its whole budget)."""
    if run.kind == "correct":
        reached = bool(metrics.get("success"))
    elif run.kind == "verify":
        reached = float(metrics["success_rate"]) >= float(metrics["target"])
    else:
        verification = metrics.get("verification")
        if verification is not None:
            reached = float(verification["success_rate"]) >= float(verification["target"])
        else:
            reached = int(metrics.get("steps", 0)) >= run.budget
    return RunStatus.SUCCEEDED if reached else RunStatus.NOT_REACHED


def correction_summary(metrics: dict[str, Any]) -> dict[str, Any]:
    keys = ("success", "steps", "initial_intensity", "final_intensity")
    return {key: metrics.get(key) for key in keys}


# -- dispatch ----------------------------------------------------------------------------------
class Dispatcher(Protocol):
    def enqueue(self, run: Run) -> None: ...

    def job_state(self, run: Run) -> str | None:
        """What the queue knows of the run's job: None (nothing: lost), "pending" or "failed: why"."""
        ...


def reconcile_queued(sessions: sessionmaker[Session], dispatcher: Dispatcher, older_than_s: float = 5.0,
                     now: dt.datetime | None = None) -> dict[str, list[int]]:
    """Queued runs the queue does not know (an API that died between commit and enqueue, a Redis
    restart without persistence) are enqueued again; runs whose job failed before it could claim
    them are failed with the queue's reason. Nothing stays queued that no worker will run."""
    now = now or utcnow()
    cutoff = now - dt.timedelta(seconds=older_than_s)
    report: dict[str, list[int]] = {"requeued": [], "failed": []}
    with sessions() as session:
        stranded = session.scalars(
            select(Run).where(Run.status == RunStatus.QUEUED, Run.created_at < cutoff).order_by(Run.id)
        ).all()
        for run in stranded:
            state = dispatcher.job_state(run)
            if state is None:
                dispatcher.enqueue(run)
                report["requeued"].append(run.id)
            elif state.startswith("failed"):
                session.execute(update(Run).where(Run.id == run.id, Run.status == RunStatus.QUEUED).values(
                    status=RunStatus.FAILED, finished_at=now, error=f"the worker could not start the job ({state})"))
                report["failed"].append(run.id)
        session.commit()
    return report


class RQDispatcher:
    """Workers elsewhere: Redis carries only the run id, on the machine or the offline queue."""

    def __init__(self, settings: Settings) -> None:
        from rq import Queue

        assert settings.redis_url
        self.settings = settings
        self.redis = redis_client(settings.redis_url)
        names = (settings.machine_queue, settings.offline_queue)
        self.queues = {name: Queue(name, connection=self.redis) for name in names}

    def job_id(self, run: Run) -> str:
        return f"{self.settings.queue_prefix}-run-{run.id}-{run.attempts}"

    def enqueue(self, run: Run) -> None:
        queue = self.settings.machine_queue if uses_machine(run) else self.settings.offline_queue
        self.queues[queue].enqueue(
            "service.jobs.execute_run", run.id, job_id=self.job_id(run),
            job_timeout=-1, result_ttl=3600, failure_ttl=86400,
        )

    def job_state(self, run: Run) -> str | None:
        from rq.exceptions import NoSuchJobError
        from rq.job import Job, JobStatus

        try:
            job = Job.fetch(self.job_id(run), connection=self.redis)
        except NoSuchJobError:
            return None
        status = job.get_status(refresh=False)
        if status in (JobStatus.FAILED, JobStatus.STOPPED, JobStatus.CANCELED):
            info = (job.latest_result().exc_string if job.latest_result() else None) or str(status)  # type: ignore[union-attr]
            return f"failed: {info.strip().splitlines()[-1]}"
        return "pending"


class EmbeddedDispatcher:
    """No Redis: the same job code in a thread of this process (a laptop, the demo)."""

    def __init__(self, settings: Settings, on_done: Callable[[int, str], None] | None = None) -> None:
        self.settings = settings
        self.threads: list[threading.Thread] = []
        self.on_done = on_done

    def enqueue(self, run: Run) -> None:
        def target() -> None:
            status = execute_run(run.id, self.settings.database_url, self.settings)
            if self.on_done:
                self.on_done(run.id, status)

        thread = threading.Thread(target=target, name=f"run-{run.id}", daemon=True)
        self.threads = [t for t in self.threads if t.is_alive()] + [thread]
        thread.start()

    def job_state(self, run: Run) -> str | None:
        alive = any(t.name == f"run-{run.id}" and t.is_alive() for t in self.threads)
        return "pending" if alive else None


def make_dispatcher(settings: Settings) -> Dispatcher:
    return RQDispatcher(settings) if settings.redis_url else EmbeddedDispatcher(settings)
