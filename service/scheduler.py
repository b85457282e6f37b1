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

A schedule whose machine is not in the machines file (removed since the schedule was made) is skipped:
it does not fire, its next due time moves on, and the other schedules fire as usual; the problem is
logged once when it appears (and when it clears), and shown where an operator looks
(`schedule_problems`: `GET /schedules` and `/health`). `run_forever` survives every error of a tick
(service.loops) and, with Redis, leaves a heartbeat that `/health` reads (`SchedulerHeartbeat`).
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterable
from typing import Any, Literal

import numpy as np
import redis
from croniter import CroniterBadDateError, croniter
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from machine_interface.errors import ConfigError
from service.db.models import FINISHED_STATUSES, Policy, Run, RunStatus, Schedule, utcnow
from service.loops import TickGuard, one_line, run_every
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
    RunSpecError,
    TrainRun,
    VerifyRun,
    schedule_options,
    verify_options,
)
from service.settings import Settings, known_machines
from service.store import activate_policy, active_policy, audit_event, verification

FINISHED = FINISHED_STATUSES
MEASURED = (RunStatus.SUCCEEDED, RunStatus.NOT_REACHED)  # a verification that ran to its end, whatever its rate
log = logging.getLogger("beamtune.scheduler")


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


def schedule_problems(settings: Settings, schedules: Iterable[Schedule]) -> dict[int, str]:
    """Why each of `schedules` that cannot fire is skipped, by id: its machine is not in the machines file
    (or the file cannot be read). Computed from the machines file on every read, so an edit of the file
    shows at once, with nothing stored."""
    try:
        machines = known_machines(settings)
    except ConfigError as exc:
        return {s.id: f"the machines file cannot be read ({exc}); the schedule is skipped" for s in schedules}
    return {s.id: f"machine '{s.machine}' is not in the machines file; the schedule is skipped"
            for s in schedules if s.machine not in machines}


class Scheduler:
    def __init__(self, sessions: sessionmaker[Session], dispatcher: Dispatcher, settings: Settings) -> None:
        self.sessions, self.dispatcher, self.settings = sessions, dispatcher, settings
        self.skipped: dict[int, str] = {}  # schedule id -> why it was skipped, as last logged
        self.refused: dict[int, str] = {}  # schedule id -> why its last firing was refused, until one is not
        self.stalled: dict[int, str] = {}  # training run id -> why its pipeline cannot take its next step

    def tick(self, now: dt.datetime | None = None) -> dict[str, list[int]]:
        now = _aware(now) or utcnow()
        # liveness is judged on the wall clock, whatever clock decides which schedules are due
        report = {"reaped": reap_stale_runs(self.sessions, self.settings.stale_after_s), "fired": [],
                  "verifying": [], "decided": [], "skipped": []}
        with contextlib.suppress(Exception):  # the queue may be down: the next tick (or the API) tries again
            report["requeued"] = reconcile_queued(self.sessions, self.dispatcher)["requeued"]
        with self.sessions() as session:
            enabled = session.scalars(
                select(Schedule).where(Schedule.enabled.is_(True)).order_by(Schedule.id)
                .with_for_update(skip_locked=True)
            ).all()
            unfit = schedule_problems(self.settings, enabled)
            problems = {s.id: self.refused[s.id] for s in enabled if s.id in self.refused} | unfit
            fired: list[Run] = []
            for schedule in enabled:
                due_at = _aware(schedule.next_due_at)
                due = due_at is not None and due_at <= now
                if due:
                    # skipped or fired, a due schedule's next due time moves on: a machine put back in the
                    # file is not met with a burst of missed re-trainings
                    schedule.next_due_at = next_due(schedule.cron, now)
                if schedule.id in unfit:
                    continue
                trigger = None if due else self._slower(session, schedule)
                if not due and trigger is None:
                    continue
                try:
                    fired.append(self._fire(session, schedule, now, trigger=trigger))
                except RunSpecError as exc:  # its params no longer pass today's checks: the others still fire
                    self.refused[schedule.id] = problems[schedule.id] = (
                        f"its training run is refused ({exc}); the schedule is skipped")
                else:
                    self.refused.pop(schedule.id, None)
                    problems.pop(schedule.id, None)
            session.commit()
        report["skipped"] = sorted(problems)
        self._report_skipped(problems, {s.id: s.name for s in enabled})
        for run in fired:
            report["fired"].append(run.id)
            with contextlib.suppress(Exception):  # committed as queued: the reconciler enqueues it later
                self.dispatcher.enqueue(run)
        report["verifying"], report["decided"] = self._advance(now)
        return report

    def _report_skipped(self, problems: dict[int, str], names: dict[int, str]) -> None:
        """Log a skipped schedule when its problem appears or changes, and when it clears; not every tick."""
        for schedule_id, problem in problems.items():
            if self.skipped.get(schedule_id) != problem:
                log.warning("schedule '%s' (id %d): %s", names.get(schedule_id, "?"), schedule_id, problem)
        for schedule_id in self.skipped.keys() - problems.keys():
            if schedule_id in names:  # still enabled: it fires again
                log.warning("schedule '%s' (id %d) fires again", names[schedule_id], schedule_id)
        self.skipped = dict(problems)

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
                    # stops once it can no longer reach the confirmed episodes that verify it (one run's: earlier
                    # verifications do not count towards it): the verdict is known, the rest (and the
                    # incumbent's episodes) would only cost machine time
                    needed = verification(session, candidate).needed
                    stop = episodes - needed + 1 if needed <= episodes else None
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
                    try:
                        to_enqueue.append(create_run(session, self.settings, request, created_by=train.created_by,
                                                     schedule_id=train.schedule_id))
                    except RunSpecError as exc:  # its machine left the machines file: the pipeline waits for it
                        self._stall(train.id, f"its {role} verification is refused ({exc})")
                        continue
                    self.stalled.pop(train.id, None)
                    verifying.append(train.id)
                    continue
                train.metrics = {**train.metrics, "promotion": self._decide(session, train, verifies, now)}
                decided.append(train.id)
            session.commit()
        for run in to_enqueue:
            with contextlib.suppress(Exception):  # as above: the reconciler enqueues it later
                self.dispatcher.enqueue(run)
        return verifying, decided

    def _stall(self, train_id: int, why: str) -> None:
        """Log a pipeline that cannot go on once per reason, not every tick."""
        if self.stalled.get(train_id) != why:
            log.warning("the pipeline of training run %d waits: %s", train_id, why)
        self.stalled[train_id] = why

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


HEARTBEAT_KEEP_S = 7 * 86400  # a scheduler that stopped is still reported, with when it last ticked


def heartbeat_key(prefix: str) -> str:
    return f"{prefix}:scheduler:heartbeat"


class SchedulerHeartbeat:
    """The scheduler's latest tick in Redis (when, how it went, when the next is due, what it skipped), so
    `/health` can say whether a scheduler is alive: it is a process of its own, nothing else sees it."""

    def __init__(self, client: redis.Redis, prefix: str) -> None:
        self.client, self.key = client, heartbeat_key(prefix)
        self.down = False  # Redis did not take the last beat (logged once, not every tick)

    def beat(self, guard: TickGuard, interval_s: float, skipped: dict[int, str]) -> None:
        value = {"at": time.time(), "host": socket.gethostname(), "pid": os.getpid(), "interval_s": interval_s,
                 "next_tick_in_s": guard.delay(interval_s), "failures": guard.failures,
                 "last_error": guard.last_error if guard.failures else None, "last_ok": guard.last_ok,
                 "skipped": {str(k): why for k, why in sorted(skipped.items())}}
        try:
            self.client.set(self.key, json.dumps(value), ex=HEARTBEAT_KEEP_S)
        except redis.RedisError as exc:
            if not self.down:
                log.warning("scheduler: heartbeat not written (%s); /health cannot see this scheduler meanwhile",
                            one_line(exc))
            self.down = True
            return
        self.down = False


def scheduler_status(raw: bytes | str | None, now: float | None = None) -> dict[str, Any]:
    """What `/health` says of the scheduler, from its heartbeat: alive while its next tick is not overdue
    (its interval, or its back-off while ticks fail, plus a grace for a slow tick)."""
    if raw is None:
        return {"alive": False, "why": "no scheduler has ticked (start one: beamtune scheduler)"}
    try:
        beat = json.loads(raw)
        age = (time.time() if now is None else now) - float(beat["at"])
        expected = float(beat["next_tick_in_s"])
        alive = age <= expected + max(10.0, 2 * float(beat["interval_s"]))
        out: dict[str, Any] = {"alive": alive, "last_tick_age_s": round(age, 1), "host": beat["host"],
                               "pid": beat["pid"], "failures": beat["failures"], "last_error": beat["last_error"],
                               "skipped": beat["skipped"]}
    except (ValueError, KeyError, TypeError) as exc:  # another version's heartbeat: say so, not fail /health
        return {"alive": False, "why": f"the scheduler's heartbeat cannot be read ({one_line(exc)})"}
    if not alive:
        out["why"] = f"no tick for {age:.0f} s (the next was due {expected:g} s after the last)"
    elif beat["failures"]:
        out["why"] = f"its last {beat['failures']} ticks failed ({beat['last_error']})"
    return out


def run_forever(scheduler: Scheduler, interval_s: float, stop: threading.Event,
                clock: Callable[[], dt.datetime] = utcnow, heartbeat: SchedulerHeartbeat | None = None,
                guard: TickGuard | None = None) -> None:
    """Tick every `interval_s` until `stop` is set; a failing tick is logged and backed off (service.loops),
    never the end of the loop, and each tick, good or not, is a heartbeat. The back-off stops at half a
    machine lease: the tick reaps and re-enqueues what an outage stranded, soon after the outage ends."""
    guard = guard or TickGuard("scheduler", log,
                               max_backoff_s=max(interval_s, scheduler.settings.lock_lease_s / 2))

    def beat(_: bool) -> None:
        if heartbeat is not None:
            heartbeat.beat(guard, interval_s, scheduler.skipped)

    run_every(guard, lambda: scheduler.tick(clock()), interval_s, stop, after=beat)


def initial_due(cron: str, now: dt.datetime | None = None) -> dt.datetime:
    return next_due(cron, _aware(now) or utcnow())
