"""Scheduled re-training: cron schedules in SQL, and the pipeline train -> verify -> promote.

`tick(now)` is everything the `beamtune scheduler` loop does once; the clock is an
argument so tests (and `bench shift`, on a simulated clock) can move time. A due schedule
enqueues a training run on the machine that starts as its `warm_start` option says (service.runs
.training: 'none' from scratch, 'data' the machine's stored real transitions with fresh weights,
the default, or 'data+policy' with the active policy's weights; `stored_data_last` keeps only the
most recent stored transitions) and adds fresh ones. A schedule with a `trigger` also
fires when corrections get longer: the median machine time (writes + readings) of the machine's
last `corrections` corrections since its last re-training is above `median_machine_time_above`.
When a training succeeds, the new policy is verified; then, if it is verified by the rule of a
promotion by hand (service.store.verification: VERIFIED_EPISODES confirmed episodes since its
training), the active one on the same seeded starts; the new one is promoted only if the paired
comparison on those starts shows it better at the schedule's `promotion_alpha` (service.promotion: a
margin noise cannot fake). The new policy's verification stops as soon as it can no longer be
verified, and then the active one is not verified at all: on a real machine the verifications are
most of a re-training's machine time (`bench shift`). Promotions are audited.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import threading
from collections.abc import Callable
from typing import Any, Literal

import numpy as np
from croniter import CroniterBadDateError, croniter
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.db.models import FINISHED_STATUSES, Policy, Run, RunStatus, Schedule, utcnow
from service.promotion import paired_comparison
from service.runs.create import create_run
from service.runs.dispatch import Dispatcher
from service.runs.lifecycle import reap_stale_runs
from service.runs.reconcile import reconcile_queued
from service.runs.requests import (
    DEFAULT_PROMOTION_ALPHA,
    DEFAULT_VERIFY_EPISODES,
    FiredTrigger,
    PipelineStep,
    TrainRun,
    VerifyRun,
    schedule_options,
    verify_options,
)
from service.settings import Settings
from service.store import activate_policy, active_policy, audit_event, verification

FINISHED = FINISHED_STATUSES
MEASURED = (RunStatus.SUCCEEDED, RunStatus.NOT_REACHED)  # a verification that ran to its end, whatever its rate


def next_due(cron: str, after: dt.datetime) -> dt.datetime:
    due: dt.datetime = croniter(cron, after).get_next(dt.datetime)
    return due if due.tzinfo else due.replace(tzinfo=dt.UTC)


def valid_cron(cron: str) -> bool:
    return cron_problem(cron) is None


def cron_problem(cron: str) -> str | None:
    """Why `cron` cannot drive a schedule, or None: not five fields, not cron, or a date that never comes
    (`0 0 31 2 *`: croniter searches its 50-year window, then raises CroniterBadDateError)."""
    if len(cron.split()) != 5 or not croniter.is_valid(cron):
        return f"'{cron}' is not a five-field cron expression"
    try:
        next_due(cron, utcnow())
    except CroniterBadDateError:
        return f"'{cron}' never fires (no such date in the next 50 years)"
    return None


def _aware(value: dt.datetime | None) -> dt.datetime | None:
    """SQLite hands back naive datetimes; everything here is UTC."""
    return value.replace(tzinfo=dt.UTC) if value is not None and value.tzinfo is None else value


class Scheduler:
    def __init__(self, sessions: sessionmaker[Session], dispatcher: Dispatcher, settings: Settings) -> None:
        self.sessions, self.dispatcher, self.settings = sessions, dispatcher, settings

    def tick(self, now: dt.datetime | None = None) -> dict[str, list[int]]:
        now = now or utcnow()
        # liveness is judged on the wall clock, whatever clock decides which schedules are due
        report = {"reaped": reap_stale_runs(self.sessions, self.settings.stale_after_s), "fired": [],
                  "verifying": [], "decided": []}
        with contextlib.suppress(Exception):  # the queue may be down: the next tick (or the API) tries again
            report["requeued"] = reconcile_queued(self.sessions, self.dispatcher)["requeued"]
        with self.sessions() as session:
            due = session.scalars(
                select(Schedule).where(Schedule.enabled.is_(True), Schedule.next_due_at <= now)
                .with_for_update(skip_locked=True)
            ).all()
            fired: list[Run] = []
            for schedule in due:
                fired.append(self._fire(session, schedule, now))
                schedule.next_due_at = next_due(schedule.cron, now)
            due_ids = {s.id for s in due}
            triggered = session.scalars(
                select(Schedule).where(Schedule.enabled.is_(True)).with_for_update(skip_locked=True)
            ).all()
            for schedule in triggered:
                if schedule.id not in due_ids and schedule_options(schedule).trigger is not None:
                    why = self._slower(session, schedule)
                    if why is not None:
                        fired.append(self._fire(session, schedule, now, trigger=why))
            session.commit()
        for run in fired:
            report["fired"].append(run.id)
            with contextlib.suppress(Exception):  # committed as queued: the reconciler enqueues it later
                self.dispatcher.enqueue(run)
        report["verifying"], report["decided"] = self._advance(now)
        return report

    def _fire(self, session: Session, schedule: Schedule, now: dt.datetime,
              trigger: FiredTrigger | None = None) -> Run:
        """The schedule's training run, started as its options say. A 'data+policy' warm start on a machine
        with no active policy of the schedule's algorithm (the first re-training) starts from the data."""
        options = schedule_options(schedule)
        warm = options.warm_start
        fallback: str | None = None
        if warm == "data+policy":
            current = active_policy(session, schedule.machine)
            if current is None or current.algorithm != schedule.algorithm:
                fallback = ("no active policy" if current is None else
                            f"the active policy is {current.algorithm}") + ": started from the data"
                warm = "data"
        # the pipeline verifies the candidate beside the incumbent: no closing verification of its own
        request = TrainRun(machine=schedule.machine, algorithm=schedule.algorithm, budget=schedule.budget,
                           params=schedule.params, seed=options.seed, verify_episodes=0, warm_start=warm,
                           stored_data_last=options.stored_data_last if warm != "none" else None,
                           trigger=trigger, warm_start_fallback=fallback)
        run = create_run(session, self.settings, request, created_by=f"schedule:{schedule.name}",
                         schedule_id=schedule.id)
        schedule.last_fired_at = now
        return run

    def _slower(self, session: Session, schedule: Schedule) -> FiredTrigger | None:
        """Why the schedule's corrections trigger a re-training now, or None. Counted by run order (not by
        time: a simulated shift's clock is not the rows' clock): corrections after the schedule's last
        training, and none while one of its pipelines is still going."""
        trigger = schedule_options(schedule).trigger
        if trigger is None:
            return None
        k, above = trigger.corrections, trigger.median_machine_time_above
        last_train = session.scalar(select(Run).where(Run.schedule_id == schedule.id, Run.kind == "train")
                                    .order_by(Run.id.desc()).limit(1))
        if last_train is not None and (last_train.status not in FINISHED or (
                last_train.status == RunStatus.SUCCEEDED and "promotion" not in last_train.metrics)):
            return None
        query = select(Run).where(Run.machine == schedule.machine, Run.kind == "correct", Run.status.in_(MEASURED))
        if last_train is not None:
            query = query.where(Run.id > last_train.id)
        recent = session.scalars(query.order_by(Run.id.desc()).limit(k)).all()
        if len(recent) < k:
            return None
        times = [int(r.metrics.get("writes") or 0) + int(r.metrics.get("readings") or 0) for r in recent]
        median = float(np.median(times))
        if median <= above:
            return None
        return FiredTrigger(corrections=[r.id for r in recent], median_machine_time=median,
                            median_machine_time_above=above)

    def _advance(self, now: dt.datetime) -> tuple[list[int], list[int]]:
        verifying: list[int] = []
        decided: list[int] = []
        to_enqueue: list[Run] = []
        with self.sessions() as session:
            trains = session.scalars(
                select(Run).where(Run.kind == "train", Run.schedule_id.is_not(None), Run.status == RunStatus.SUCCEEDED)
            ).all()
            for train in trains:
                if "promotion" in train.metrics:
                    continue
                schedule = session.get(Schedule, train.schedule_id)
                episodes = schedule_options(schedule).verify_episodes if schedule else DEFAULT_VERIFY_EPISODES
                verifies = self._pipeline_verifications(session, train)
                if any(r.status not in FINISHED for r in verifies.values()):
                    continue
                roles = verifies
                candidate = session.get_one(Policy, train.result_policy_id)
                incumbent = active_policy(session, train.machine)
                step: tuple[Literal["candidate", "incumbent"], int, int, int | None] | None = None
                if "candidate" not in roles:
                    # stops once it can no longer reach the confirmed episodes that verify it: the verdict is
                    # known, the rest (and the incumbent's episodes) would only cost machine time
                    so_far = verification(session, candidate)
                    missing = so_far.needed - so_far.confirmed
                    stop = episodes - missing + 1 if 0 < missing <= episodes else None
                    step = ("candidate", candidate.id, episodes, stop)
                elif (incumbent is not None and incumbent.id != candidate.id and "incumbent" not in roles
                      and roles["candidate"].status in MEASURED and verification(session, candidate).verified):
                    # the incumbent on the same starts, only for a verified candidate (one that is not cannot
                    # be promoted whatever the incumbent does)
                    step = ("incumbent", incumbent.id, int(roles["candidate"].metrics.get("n_episodes", episodes)),
                            None)
                if step is not None:
                    role, policy_id, budget, stop_after = step
                    request = VerifyRun(machine=train.machine, budget=budget, policy=policy_id,
                                        stop_after_failures=stop_after,
                                        pipeline=PipelineStep(train_run=train.id, role=role))
                    to_enqueue.append(create_run(session, self.settings, request, created_by=train.created_by,
                                                 schedule_id=train.schedule_id))
                    verifying.append(train.id)
                    continue
                train.metrics = {**train.metrics, "promotion": self._decide(session, train, verifies, now)}
                decided.append(train.id)
            session.commit()
        for run in to_enqueue:
            with contextlib.suppress(Exception):  # as above: the reconciler enqueues it later
                self.dispatcher.enqueue(run)
        return verifying, decided

    @staticmethod
    def _pipeline_verifications(session: Session, train: Run) -> dict[str, Run]:
        """The verifications the pipeline made for `train`, by role (candidate, incumbent)."""
        found: dict[str, Run] = {}
        for run in session.scalars(select(Run).where(Run.kind == "verify", Run.schedule_id == train.schedule_id)):
            step = verify_options(run).pipeline
            if step is not None and step.train_run == train.id:
                found[step.role] = run
        return found

    def _decide(self, session: Session, train: Run, by_role: dict[str, Run], now: dt.datetime) -> dict[str, Any]:
        candidate = by_role.get("candidate")
        if candidate is None or candidate.status not in MEASURED:
            return {"promoted": False, "reason": "the new policy's verification did not complete",
                    "at": now.isoformat()}
        new = candidate.metrics
        incumbent = by_role.get("incumbent")
        old = incumbent.metrics if incumbent is not None and incumbent.status in MEASURED else None
        current = active_policy(session, train.machine)
        if old is not None and current is not None and current.id != incumbent.policy_id:  # type: ignore[union-attr]
            return {"promoted": False, "reason": "the active policy changed during the pipeline", "at": now.isoformat()}
        policy = session.get_one(Policy, train.result_policy_id)
        checked = verification(session, policy)  # the rule of a promotion by hand: never promoted unverified
        comparison: dict[str, Any] | None = None
        if old is not None:
            schedule = session.get(Schedule, train.schedule_id)
            alpha = schedule_options(schedule).promotion_alpha if schedule else DEFAULT_PROMOTION_ALPHA
            comparison = paired_comparison(new.get("per_episode"), old.get("per_episode"), alpha)
        promote = checked.verified and (comparison is None or bool(comparison["better"]))
        if promote:
            activate_policy(session, policy)
            audit_event(session, "promote", who=train.created_by, machine=train.machine, run_id=train.id, details={
                "policy": policy.id, "previous": current.id if current else None, "verified": True,
                "confirmed": checked.confirmed, "episodes": checked.episodes,
                "verification_runs": list(checked.runs), "schedule": train.schedule_id, "comparison": comparison})
        decision: dict[str, Any] = {
            "promoted": promote, "new": {k: new[k] for k in ("success_rate", "mean_episode_length")},
            "old": {k: old[k] for k in ("success_rate", "mean_episode_length")} if old else None,
            "policy_id": train.result_policy_id, "at": now.isoformat(), "comparison": comparison,
            "verification_runs": {str(role): r.id for role, r in by_role.items()},
        }
        if not checked.verified:
            decision["reason"] = f"the new policy is {checked.words()}"
        elif comparison is not None and not comparison["better"]:
            decision["reason"] = f"the new policy is {comparison['why']}"
        return decision


def run_forever(scheduler: Scheduler, interval_s: float, stop: threading.Event,
                clock: Callable[[], dt.datetime] = utcnow) -> None:
    while not stop.is_set():
        scheduler.tick(clock())
        stop.wait(interval_s)


def initial_due(cron: str, now: dt.datetime | None = None) -> dt.datetime:
    return next_due(cron, _aware(now) or utcnow())
