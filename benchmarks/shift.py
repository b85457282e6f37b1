"""A simulated shift through the service's own parts: `beamtune bench shift`
(benchmarks/decisions/036-shift-bench-first-run.md).

One shift per strategy, each on its own embedded store (SQLite in a temporary directory) and its
own simulated machine (the twin or the simulator, drifting on its clock), with the same seeded
injector trips at the same simulated times and settings:

- `no-policy`: no policy; "correct now" uses the default optimiser;
- `trained-once`: a policy trained at the start (train -> verify -> promote), never re-trained;
- `warm-retrain`: the same start, then a schedule re-trains from the store and the active policy
  (`warm_start` "data+policy"), promoted only by the scheduler's rule;
- `cold-retrain`: the same start, then a schedule re-trains from scratch (`warm_start` "none").

Nothing here trains or corrects. Every correction is `POST /machines/{name}/correct` of the API
(in-process, `fastapi.testclient`), every training and verification is a run made by
`service.runs.create.create_run` (the API's, the scheduler's) and executed by `service.runs.handlers.execute_run` in
the embedded dispatcher's threads on the shared machine state, and the scheduler is the service's
`Scheduler.tick(now)` with `now` on the simulated clock (the machine's `clock_s`: every write and
reading advances it at FERMI's timing; idle time is `advance_clock`). The shift runner only moves the
clock while nothing runs, injects the trips (`service.machine_state.inject_fault`, audited) and calls
"correct now".

An injector trip that lands on a training (`--on-training preempt`, the default, what an operator
wants): the runner asks "correct now" with `preempt=true`; the training pauses after its current step
(`service.runs.preemption.Preemption`), the trip's setting is applied while it is paused, the correction
runs, the training takes the machine back where the correction left it and goes on. The runner holds
the embedded machine lock's line between the training's pause and the correction's start, so that
the setting lands before the correction's first reading (not under either run's feet). The step at
which the training pauses depends on thread timing (one or two steps): a shift with a pre-emption
is reproducible up to that. `--on-training queue` holds the trip until the training ends (as if it
came then): fully reproducible. A trip that lands on a verification or a correction (neither may be
pre-empted: the verdict would be skewed) is held until it ends, in both modes.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import math
import os
import platform
import statistics
import subprocess
import tempfile
import time
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.runs.requests import (
    DEFAULT_BUDGET,
    DEFAULT_VERIFY_EPISODES,
    HAND_OVER_AFTER,
    CorrectOptions,
    train_options,
    verify_options,
)

STRATEGIES = ("no-policy", "trained-once", "warm-retrain", "cold-retrain")
ENVS = ("twin", "sim")
REGIMES = ("none", "day", "month")
MACHINE = "shift-machine"
API = "/api/v1"
T0 = dt.datetime(2026, 1, 5, tzinfo=dt.UTC)  # the shift's simulated start (a Monday, 00:00 UTC)
INITIAL_CRON = "0 0 1 1 *"  # the initial training's schedule: due at the start, not again within a shift
INJECTOR = -1  # the shift runner's mark on the embedded machine lock while it applies a trip
WARM_START = {"warm-retrain": "data+policy", "cold-retrain": "none"}
# Fallback timing while a machine has no clock of its own (FERMI: 0.5 s + 0.02 s x shots + 0.25 s)
WRITE_S, READING_S = 0.5, 0.02 * 11 + 0.25


@dataclass(frozen=True)
class ShiftConfig:
    env: str = "twin"
    regime: str = "day"
    hours: float = 24.0
    seed: int = 0
    algorithm: str = "me-trpo"
    params: dict[str, Any] = field(default_factory=dict)
    initial_budget: int = 300  # real steps of the training at the start
    warm_budget: int = 50  # real steps of a warm re-training
    cold_budget: int = 300  # real steps of a re-training from scratch (the initial one's, by default)
    stored_data_last: int | None = None  # a warm re-training learns from only the latest N stored transitions
    # besides the cron, re-train when the median machine time of the last K corrections is above T
    trigger_corrections: int | None = None
    trigger_machine_time: float | None = None
    cron: str = "0 */8 * * *"  # the re-training schedule (UTC on the simulated clock)
    verify_episodes: int = DEFAULT_VERIFY_EPISODES  # the pipeline's verification of candidate and incumbent
    fault_every_s: float = 1800.0  # mean time between injector trips (exponential, seeded)
    correct_max_steps: int = DEFAULT_BUDGET["correct"]  # "correct now"'s budget (the API's default)
    # a policy's correction hands over to the default optimiser after N steps (0: never; the API's default)
    hand_over_after: int = HAND_OVER_AFTER
    tick_s: float = 300.0  # the scheduler's period on the simulated clock
    on_training: str = "preempt"  # preempt | queue (what a trip does to a training that holds the machine)
    threads: int = 1  # torch threads
    sim_drift: float = 0.0  # env sim only, until the simulator has a clock: random walk per write (raw counts)

    def budget(self, strategy: str) -> int:
        return self.warm_budget if strategy == "warm-retrain" else self.cold_budget


@dataclass(frozen=True)
class Fault:
    index: int
    due_s: float  # simulated seconds since the shift's start
    seed: int  # of the random setting (FaultRequest.seed)


def fault_schedule(config: ShiftConfig) -> list[Fault]:
    """The seeded injector trips of a shift: exponential gaps of mean `fault_every_s`, the same for
    every strategy (they depend on the seed, the length and the rate only)."""
    rng = np.random.default_rng([config.seed, 0xFA17])
    faults: list[Fault] = []
    t = 0.0
    end = config.hours * 3600.0
    while True:
        t += float(rng.exponential(config.fault_every_s))
        if t >= end:
            return faults
        faults.append(Fault(len(faults), round(t, 3), int(rng.integers(0, 2**31 - 1))))


def machines_toml(config: ShiftConfig) -> str:
    """The shift's one machine: the twin (or simulator), seeded, drifting on its clock (where it has one)."""
    from machine_interface.fermi_sim import FermiSimOptions
    from machine_interface.fermi_twin import FermiTwinOptions

    backend_options: dict[str, Any] = {"seed": config.seed}
    if config.env == "twin":
        backend, table, fields = "fermi_twin", "twin", FermiTwinOptions.model_fields
    elif config.env == "sim":
        backend, table, fields = "fermi_sim", "sim", FermiSimOptions.model_fields
        if config.sim_drift:
            backend_options["drift"] = config.sim_drift
    else:
        raise ValueError(f"unknown env '{config.env}'; choose one of {', '.join(ENVS)}")
    if "drift_regime" in fields:
        backend_options["drift_regime"] = config.regime
    elif config.regime != "none":
        backend_options.pop("drift_regime", None)  # a machine without a clock: the regime cannot apply (recorded)
    lines = ["[[machines]]", f'name = "{MACHINE}"', f'backend = "{backend}"', "", f"[machines.{table}]"]
    lines += [f"{key} = {json.dumps(value)}" for key, value in backend_options.items()]
    return "\n".join(lines) + "\n"


def regime_applies(config: ShiftConfig) -> bool:
    from machine_interface.fermi_sim import FermiSimOptions
    from machine_interface.fermi_twin import FermiTwinOptions

    fields = FermiTwinOptions.model_fields if config.env == "twin" else FermiSimOptions.model_fields
    return "drift_regime" in fields


def _uptime() -> str:
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True, timeout=5).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return ""


class ShiftRunner:
    """One strategy's shift (see the module's docstring)."""

    def __init__(self, strategy: str, config: ShiftConfig, workdir: Path,
                 log: Callable[[str], None] | None = None) -> None:
        if strategy not in STRATEGIES:
            raise ValueError(f"unknown strategy '{strategy}'; choose from {', '.join(STRATEGIES)}")
        if config.on_training not in ("preempt", "queue"):
            raise ValueError("on_training must be 'preempt' or 'queue'")
        self.strategy, self.config, self.workdir = strategy, config, workdir
        self.log = log or (lambda _message: None)
        self.faults = fault_schedule(config)
        self.corrections: list[dict[str, Any]] = []
        self.samples: list[tuple[float, float]] = []  # (clock h, true intensity) while the machine is idle
        self.runs_seen: dict[int, dict[str, Any]] = {}  # run id -> kind, start and end on the clock
        self.ticks: list[dict[str, Any]] = []  # the scheduler's firings and decisions on the clock
        self._idle_s = 0.0  # fallback clock: idle time, for a machine without a clock of its own
        self._contexts = contextlib.ExitStack()

    # -- setup ------------------------------------------------------------------------------------
    def __enter__(self) -> ShiftRunner:
        from fastapi.testclient import TestClient

        from service.api.app import create_app
        from service.db import migrate
        from service.scheduler import Scheduler
        from service.settings import AuthSettings, Settings, known_machines

        self.workdir.mkdir(parents=True, exist_ok=True)
        url = f"sqlite:///{self.workdir / f'{self.strategy}.db'}"
        migrate.upgrade(url)
        machines = self.workdir / "machines.toml"
        machines.write_text(machines_toml(self.config))
        # liveness on the wall clock: a 2-core machine shared with other work may starve a heartbeat for seconds
        self.settings = Settings(database_url=url, redis_url=None, machines=machines, stale_after_s=600.0,
                                 lock_lease_s=600.0, auth=AuthSettings(disabled=True))
        app = create_app(self.settings)
        self.client = self._contexts.enter_context(TestClient(app))
        state = app.state.beamtune
        self.engine, self.sessions, self.dispatcher = state.engine, state.sessions, state.dispatcher
        self.scheduler = Scheduler(self.sessions, self.dispatcher, self.settings)
        self.machine_config = known_machines(self.settings)[MACHINE]
        self._shared = self._open_shared()
        return self

    def __exit__(self, *exc: object) -> None:
        self._cancel_active()
        with contextlib.suppress(Exception):
            self._shared.store.close()
        self._contexts.close()

    def _open_shared(self) -> Any:
        from machine_interface.config import open_machine
        from machine_interface.shared import SharedMachine
        from service.machine_state import SqlStateStore

        store = SqlStateStore(self.engine, self.machine_config.backend)
        store.ensure(MACHINE)
        return SharedMachine(MACHINE, open_machine(self.machine_config).inner, store)

    # -- the clock --------------------------------------------------------------------------------
    @property
    def has_clock(self) -> bool:
        return hasattr(self._shared.inner, "advance_clock")

    def clock(self) -> float:
        """Simulated seconds since the shift's start: the machine's clock (its shared state)."""
        if self.has_clock:
            return float(self._shared.clock_s)
        return self._idle_s + self._machine_seconds()

    def _machine_seconds(self) -> float:
        """Fallback only (a machine without a clock): the audited writes and recorded readings at FERMI's timing."""
        from sqlalchemy import func, select

        from service.db.models import AuditEvent, TransitionRow

        with self.sessions() as session:
            writes = session.scalar(select(func.count()).where(AuditEvent.event == "write")) or 0
            readings = session.scalar(select(func.count()).select_from(TransitionRow)) or 0
        return WRITE_S * writes + READING_S * readings

    def advance(self, seconds: float) -> None:
        if seconds <= 0:
            return
        if self.has_clock:
            self._shared.advance_clock(seconds)
        else:
            self._idle_s += seconds

    def now(self) -> dt.datetime:
        return T0 + dt.timedelta(seconds=self.clock())

    # -- the service --------------------------------------------------------------------------------
    def post(self, path: str, **kwargs: Any) -> Any:
        response = self.client.post(f"{API}{path}", **kwargs)
        if response.status_code >= 400:
            raise RuntimeError(f"POST {path}: {response.status_code} {response.text}")
        return response.json()

    def _schedule(self, name: str, cron: str, budget: int, warm_start: str, first_due: dt.datetime) -> int:
        """A schedule made through the API (warm start and seed in its options); its first due time set on
        the simulated clock (the API computes it on the wall clock)."""
        from service.db.models import Schedule

        body = {"name": name, "machine": MACHINE, "cron": cron, "algorithm": self.config.algorithm,
                "budget": budget, "params": self.config.params, "verify_episodes": self.config.verify_episodes,
                "warm_start": warm_start, "seed": self.config.seed}
        if warm_start == "data+policy" and self.config.stored_data_last is not None:
            body["stored_data_last"] = self.config.stored_data_last  # forget what the drift made stale
        if name == "retrain" and self.config.trigger_corrections is not None:
            body.update(trigger_corrections=self.config.trigger_corrections,
                        trigger_machine_time=self.config.trigger_machine_time)
        created = self.post("/schedules", json=body)
        with self.sessions() as session:  # the API computes the first due time on the wall clock
            schedule = session.get_one(Schedule, created["id"])
            schedule.next_due_at = first_due
            session.commit()
        return int(created["id"])

    def _active(self) -> list[Any]:
        from sqlalchemy import select

        from service.db.models import ACTIVE_STATUSES, Run

        with self.sessions() as session:
            return list(session.scalars(select(Run).where(Run.machine == MACHINE, Run.status.in_(ACTIVE_STATUSES))
                                        .order_by(Run.id)).all())

    def _run(self, run_id: int) -> Any:
        from service.db.models import Run

        with self.sessions() as session:
            return session.get_one(Run, run_id)

    def _wait(self, run_id: int, until: Callable[[Any], bool], what: str, timeout_s: float = 3600.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            run = self._run(run_id)
            if until(run):
                return run
            time.sleep(0.02)
        raise RuntimeError(f"run {run_id} did not {what} within {timeout_s:.0f} s")

    def _track(self) -> None:
        """Each run's start and end on the simulated clock (as the runner sees them)."""
        from sqlalchemy import select

        from service.db.models import FINISHED_STATUSES, Run, RunStatus

        clock = None
        with self.sessions() as session:
            runs = session.scalars(select(Run).where(Run.machine == MACHINE)).all()
        for run in runs:
            run_id, status = run.id, run.status
            seen = self.runs_seen.get(run_id)
            if seen is None and status != RunStatus.QUEUED:
                clock = self.clock() if clock is None else clock
                seen = self.runs_seen[run_id] = {"id": run_id, "kind": run.kind, "start_h": clock / 3600,
                                                 "end_h": None, "schedule_id": run.schedule_id, "role": _role(run)}
            if seen is not None and seen["end_h"] is None and status in FINISHED_STATUSES:
                clock = self.clock() if clock is None else clock
                seen["end_h"], seen["status"] = clock / 3600, str(status)

    def _cancel_active(self) -> None:
        for run in self._active():
            with contextlib.suppress(Exception):
                self.client.post(f"{API}/runs/{run.id}/cancel")
        deadline = time.monotonic() + 120
        while self._active() and time.monotonic() < deadline:
            time.sleep(0.05)

    def _tick(self) -> None:
        report = self.scheduler.tick(self.now())
        if report["fired"] or report["decided"]:
            self.ticks.append({"clock_h": self.clock() / 3600, **{k: report[k] for k in ("fired", "decided")}})

    def _sample(self) -> None:
        intensity = float(self._shared.true_intensity())
        reference = float(self.machine_config.reference_intensity)
        self.samples.append((self.clock() / 3600, intensity / reference))

    # -- trips and corrections ----------------------------------------------------------------------
    def _inject(self, fault: Fault) -> dict[str, Any]:
        from service.machine_state import FaultRequest, inject_fault

        return inject_fault(self.engine, self.machine_config, FaultRequest(kind="setting", seed=fault.seed),
                            who="shift:injector-trip")

    def _correct_body(self) -> dict[str, Any]:
        from service.store import active_policy

        body: dict[str, Any] = {"max_steps": self.config.correct_max_steps, "seed": self.config.seed}
        with self.sessions() as session:
            if active_policy(session, MACHINE) is not None:
                body["hand_over_after"] = self.config.hand_over_after  # a policy's correction (0: never)
        return body

    def _correct(self) -> int:
        """"Correct now" on an idle machine: the active policy if there is one, else the default optimiser."""
        return int(self.post(f"/machines/{MACHINE}/correct", json=self._correct_body())["run"]["id"])

    def _fault(self, fault: Fault) -> bool:
        """Apply a due trip and correct it; False when it must wait (the machine is busy in a way that
        neither pre-emption nor a setting from outside may touch)."""
        from service.db.models import FINISHED_STATUSES, RunStatus
        from service.locks import _line

        active = self._active()
        preempted: int | None = None
        start = self.clock()
        if not active:
            trip = self._inject(fault)
            correction = self._correct()
        else:
            holder = active[0]
            if not (self.config.on_training == "preempt" and holder.kind == "train"
                    and holder.status == RunStatus.RUNNING and holder.dataset_id is None):
                return False
            line = _line(MACHINE)
            with line.condition:
                if line.holder != holder.id:  # not holding the machine yet (or done): try again later
                    return False
                line.holder = INJECTOR  # the training keeps its token; its release after its step is then a no-op
            try:
                answer = self.client.post(f"{API}/machines/{MACHINE}/correct", params={"preempt": "true"},
                                          json=self._correct_body())
                if answer.status_code == 409:  # not pre-emptable now (it only just took the machine): later
                    return False
                if answer.status_code >= 400:
                    raise RuntimeError(f"correct now: {answer.status_code} {answer.text}")
                created = answer.json()["run"]
                correction = int(created["id"])
                # The service's word, not ours: a training that ended between our look and the request
                # is not pre-empted, and the correction is then an ordinary one.
                preempts = CorrectOptions.model_validate(created.get("options") or {}).preempts
                self._wait(holder.id, lambda r: r.status == RunStatus.PAUSED or r.status in FINISHED_STATUSES,
                           "pause for the correction")
                trip = self._inject(fault)
            finally:
                with line.condition:
                    if line.holder == INJECTOR:
                        line.holder = None
                    line.condition.notify_all()
            preempted = int(preempts) if preempts is not None else None
        run = self._wait(correction, lambda r: r.status in FINISHED_STATUSES, "finish the correction")
        metrics = run.metrics or {}
        true_final = metrics.get("true_final_intensity")
        threshold = float(self.machine_config.threshold)
        self.corrections.append({
            "fault": fault.index, "due_h": fault.due_s / 3600, "applied_h": start / 3600, "end_h": self.clock() / 3600,
            "fault_seed": fault.seed, "run_id": run.id, "status": str(run.status), "method": run.algorithm,
            "policy_id": run.policy_id, "preempted": preempted, "setting": trip["new_raw"],
            "success": bool(metrics.get("success")), "confirmed": bool(metrics.get("confirmed")),
            "true_final_intensity": true_final,
            "confirmed_true": bool(metrics.get("success")) and true_final is not None and true_final > threshold,
            "writes": int(metrics.get("writes", 0)), "readings": int(metrics.get("readings", 0)),
            "machine_time": int(metrics.get("writes", 0)) + int(metrics.get("readings", 0)),
            "initial_intensity": metrics.get("initial_intensity"), "final_intensity": metrics.get("final_intensity"),
            "handed_over_after": metrics.get("handed_over_after"),
        })
        self.log(f"{self.strategy}: trip {fault.index} at {fault.due_s / 3600:.2f} h -> run {run.id} "
                 f"{run.algorithm} {run.status} ({self.corrections[-1]['machine_time']} writes + readings)"
                 + (f", pre-empting run {preempted}" if preempted else ""))
        return True

    # -- the shift -----------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        import torch

        torch.set_num_threads(self.config.threads)
        started, load_before, uptime_before = time.perf_counter(), os.getloadavg(), _uptime()
        end = self.config.hours * 3600.0
        schedules: dict[str, int] = {}
        if self.strategy != "no-policy":
            schedules["initial"] = self._schedule("initial", INITIAL_CRON, self.config.initial_budget, "none", T0)
        if self.strategy in WARM_START:
            from service.scheduler import next_due

            schedules["retrain"] = self._schedule("retrain", self.config.cron, self.config.budget(self.strategy),
                                                  WARM_START[self.strategy], next_due(self.config.cron, T0))
        pending = list(self.faults)
        next_tick = 0.0
        forced_initial, busy = False, False
        while True:
            self._track()
            now = self.clock()
            if self._active():
                busy = True
                # a trip that lands on a training pre-empts it; anything else waits for the machine to be free
                if pending and now >= pending[0].due_s and self._fault(pending[0]):
                    pending.pop(0)
                else:
                    time.sleep(0.02)
                continue
            # the machine is idle: the clock moves only here, so everything below happens at the same
            # simulated time in every run with the same seed. A trip that had to wait comes first (the
            # operator's call), then the end of the shift (nothing starts after it: no re-training fired at
            # its last second), then the scheduler.
            if pending and now >= pending[0].due_s:
                self._fault(pending.pop(0))
                continue
            if now >= end:
                break
            if busy or now >= next_tick:  # a run just ended (the pipeline goes on at once) or the period is up
                busy = False
                self._tick()
                next_tick = (math.floor(now / self.config.tick_s) + 1) * self.config.tick_s
                continue
            if not forced_initial and self.strategy != "no-policy":
                forced_initial = self._promote_initial_if_refused(schedules["initial"])
            self._sample()
            target = min([end, next_tick, *(f.due_s for f in pending[:1]), *self._next_due()])
            self.advance(max(target - now, 0.0))
        self._track()
        wall = time.perf_counter() - started
        result = self._summary()
        result.update(wall_s=round(wall, 1), load_before=list(load_before), load_after=list(os.getloadavg()),
                      uptime_before=uptime_before, uptime_after=_uptime(), schedules=schedules,
                      clock_end_h=self.clock() / 3600, machine_clock=self.has_clock)
        return result

    def _next_due(self) -> list[float]:
        from sqlalchemy import select

        from service.db.models import Schedule

        with self.sessions() as session:
            due = session.scalars(select(Schedule.next_due_at).where(Schedule.enabled.is_(True))).all()
        out = []
        for value in due:
            value = value if value.tzinfo else value.replace(tzinfo=dt.UTC)
            out.append((value - T0).total_seconds())
        return [t for t in out if t > self.clock()]

    def _promote_initial_if_refused(self, schedule_id: int) -> bool:
        """The start of the shift needs a policy: if the scheduler's rule refused the first one (not verified:
        fewer than 20 confirmed verification episodes), the operator promotes it by hand with force (audited
        as promote:forced; recorded). True once the initial pipeline is decided."""
        from sqlalchemy import select

        from service.db.models import ACTIVE_STATUSES, Run, RunStatus

        with self.sessions() as session:
            train = session.scalars(select(Run).where(Run.schedule_id == schedule_id, Run.kind == "train")).first()
            if train is None or train.status in ACTIVE_STATUSES:
                return False
            if train.status != RunStatus.SUCCEEDED:
                return True  # the pipeline goes on only from a training that used its budget: nothing to promote
            decision = train.metrics.get("promotion")
            if decision is None:
                return False  # still verifying
            policy = train.result_policy_id
        if not decision.get("promoted") and policy is not None:
            self.client.post(f"{API}/machines/{MACHINE}/active-policy", json={"policy": policy, "force": True})
            self.forced_initial = {"policy": policy, "reason": decision.get("reason"), "at_h": self.clock() / 3600}
            self.log(f"{self.strategy}: initial policy {policy} promoted by hand with force ({decision.get('reason')})")
        return True

    # -- the figures -----------------------------------------------------------------------------------
    def _summary(self) -> dict[str, Any]:
        from sqlalchemy import func, select

        from service.db.models import Run, Schedule, TransitionRow

        with self.sessions() as session:
            runs = session.scalars(select(Run).where(Run.machine == MACHINE).order_by(Run.id)).all()
            steps = dict(session.execute(select(TransitionRow.run_id, func.count()).group_by(TransitionRow.run_id))
                         .all())
            names = {s.id: s.name for s in session.scalars(select(Schedule)).all()}
            trainings = []
            for run in runs:
                if run.kind not in ("train", "verify"):
                    continue
                seen = self.runs_seen.get(run.id, {})
                schedule = names.get(run.schedule_id) if run.schedule_id is not None else None
                row = {"id": run.id, "kind": run.kind, "schedule": schedule, "status": str(run.status),
                       "budget": run.budget, "real_steps": int(steps.get(run.id, 0)),
                       "start_h": seen.get("start_h"), "end_h": seen.get("end_h"), "role": _role(run),
                       "warm_start": train_options(run).warm_start if run.kind == "train" else None,
                       "created_by": run.created_by,
                       "preemptions": int((run.progress or {}).get("preemptions", 0)),
                       "stored_transitions": (run.progress or {}).get("stored_transitions")}
                if run.kind == "train":
                    row["fired_by"] = "trigger" if train_options(run).trigger is not None else "cron"
                    row["promotion"] = run.metrics.get("promotion")
                    row["policy_id"] = run.result_policy_id
                else:
                    row.update(policy_id=run.policy_id, success_rate=run.metrics.get("success_rate"),
                               pipeline_train_run=_pipeline_train_run(run))
                trainings.append(row)
        corrections = self.corrections
        retrain = [r for r in trainings if r["schedule"] == "retrain"]
        initial = [r for r in trainings if r["schedule"] == "initial"]
        promotions = [r for r in retrain if (r.get("promotion") or {}).get("promoted")]
        half = len(corrections) // 2
        return {
            "name": self.strategy,
            **correction_figures(corrections),
            # a policy that the drift leaves behind shows in the second half: more hand-overs, longer corrections
            "halves": [correction_figures(corrections[:half]), correction_figures(corrections[half:])],
            "training_real_steps": sum(r["real_steps"] for r in retrain),
            "retrain_training_steps": sum(r["real_steps"] for r in retrain if r["kind"] == "train"),
            "retrain_verification_steps": sum(r["real_steps"] for r in retrain if r["kind"] == "verify"),
            "initial_training_real_steps": sum(r["real_steps"] for r in initial),
            "retrainings": sum(1 for r in retrain if r["kind"] == "train"),
            "promotions": len(promotions),
            "policy_corrections": sum(1 for c in corrections if c["method"] == "policy"),
            "preemptions": sum(1 for c in corrections if c["preempted"]),
            "initial_forced": getattr(self, "forced_initial", None),
            "correction_rows": corrections,
            "training_rows": trainings,
            "ticks": self.ticks,
            "samples": [[round(h, 4), round(v, 4)] for h, v in self.samples],
        }


def correction_figures(corrections: list[dict[str, Any]]) -> dict[str, Any]:
    """What the operator sees of a set of corrections: how many reached a confirmed true target, their
    machine time (writes + readings), and how many a policy handed over to the default optimiser."""
    machine_times = [c["machine_time"] for c in corrections]
    n = len(corrections)
    return {
        "corrections": n,
        "confirmed_true_success_rate": sum(c["confirmed_true"] for c in corrections) / n if n else None,
        "reported_success_rate": sum(c["success"] for c in corrections) / n if n else None,
        "median_machine_time": statistics.median(machine_times) if machine_times else None,
        "mean_machine_time": statistics.fmean(machine_times) if machine_times else None,
        "handed_over": sum(1 for c in corrections if c["handed_over_after"] is not None),
    }


def settings_of(config: ShiftConfig) -> dict[str, Any]:
    return {**asdict(config), "regime_applied": regime_applies(config), "t0": T0.isoformat(),
            "faults": len(fault_schedule(config))}


def run(config: ShiftConfig, strategies: tuple[str, ...] = STRATEGIES, workdir: Path | None = None,
        log: Callable[[str], None] | None = None, partial: Path | None = None) -> dict[str, Any]:
    """Every strategy's shift, one after the other, each on its own store in `workdir` (default: a temp dir);
    with `partial`, the report so far is written there after each strategy."""
    with _workdir(workdir) as root:
        rows: list[dict[str, Any]] = []
        for strategy in strategies:
            with ShiftRunner(strategy, config, root / strategy, log=log) as runner:
                rows.append(runner.run())
            if log:
                log(f"{strategy}: {rows[-1]['corrections']} corrections, confirmed true "
                    f"{rows[-1]['confirmed_true_success_rate']}, median machine time "
                    f"{rows[-1]['median_machine_time']}, wall {rows[-1]['wall_s']} s")
            if partial is not None:
                write_json(_report(config, strategies, rows), partial)
    return _report(config, strategies, rows)


def _report(config: ShiftConfig, strategies: tuple[str, ...], rows: list[dict[str, Any]]) -> dict[str, Any]:
    return {
        "benchmark": "shift",
        "command": command_line(config, strategies),
        "settings": settings_of(config),
        "fault_schedule": [asdict(f) for f in fault_schedule(config)],
        "strategies": rows,
        "host": {"machine": platform.machine(), "python": platform.python_version(), "cpus": os.cpu_count()},
        "targets": targets(rows),
    }


@contextlib.contextmanager
def _workdir(path: Path | None) -> Iterator[Path]:
    if path is not None:
        yield path
        return
    with tempfile.TemporaryDirectory(prefix="beamtune-shift-") as tmp:
        yield Path(tmp)


def command_line(config: ShiftConfig, strategies: tuple[str, ...]) -> str:
    parts = [f"beamtune bench shift --env {config.env} --regime {config.regime} --hours {config.hours:g} "
             f"--seed {config.seed} --algorithm {config.algorithm} --initial-budget {config.initial_budget} "
             f"--warm-budget {config.warm_budget} --cold-budget {config.cold_budget} --cron '{config.cron}' "
             f"--verify-episodes {config.verify_episodes} --fault-every-min {config.fault_every_s / 60:g} "
             f"--hand-over-after {config.hand_over_after} --on-training {config.on_training} "
             f"--threads {config.threads}"]
    if config.stored_data_last is not None:
        parts.append(f"--stored-data-last {config.stored_data_last}")
    if config.trigger_corrections is not None:
        parts.append(f"--trigger-corrections {config.trigger_corrections} "
                     f"--trigger-machine-time {config.trigger_machine_time:g}")
    if tuple(strategies) != STRATEGIES:
        parts.append(f"--strategies {','.join(strategies)}")
    return " ".join(parts)


def targets(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """The issue's targets, judged on the rows present (None where a row is missing)."""
    by = {r["name"]: r for r in rows}
    out: dict[str, Any] = {}
    warm, cold, none, once = (by.get(n) for n in ("warm-retrain", "cold-retrain", "no-policy", "trained-once"))
    if warm and warm["confirmed_true_success_rate"] is not None:
        out["warm_success_ge_0.95"] = warm["confirmed_true_success_rate"] >= 0.95
        if none and none["median_machine_time"]:
            out["warm_median_machine_time_le_third_of_no_policy"] = (
                warm["median_machine_time"] <= none["median_machine_time"] / 3)
    if warm and cold:
        out["warm_retrain_steps_le_third_of_cold"] = (cold["training_real_steps"] > 0 and
                                                      warm["training_real_steps"] <= cold["training_real_steps"] / 3)
        if warm["confirmed_true_success_rate"] is not None and cold["confirmed_true_success_rate"] is not None:
            out["warm_success_not_worse_than_cold"] = (
                warm["confirmed_true_success_rate"] >= cold["confirmed_true_success_rate"])
    if once and all(h["corrections"] for h in once["halves"]):
        first, second = once["halves"]
        out["trained_once_first_half_success"] = first["confirmed_true_success_rate"]
        out["trained_once_second_half_success"] = second["confirmed_true_success_rate"]
        out["trained_once_degrades"] = second["confirmed_true_success_rate"] < first["confirmed_true_success_rate"]
        # with the hand-over every correction may still succeed: the drift then shows as machine time
        out["trained_once_median_machine_time_halves"] = [first["median_machine_time"], second["median_machine_time"]]
        out["trained_once_handed_over_halves"] = [first["handed_over"], second["handed_over"]]
    return out


def write_json(report: dict[str, Any], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(report, indent=2, default=str) + "\n")


def plot(report: dict[str, Any], path: Path) -> None:
    """Over the shift, one panel per strategy: the true intensity while idle, the corrections (green:
    confirmed true target, red: not; area ~ sqrt of machine time), re-trainings (grey spans), promotions (^)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = report["strategies"]
    fig, axes = plt.subplots(len(rows), 1, figsize=(11, 2.6 * len(rows)), sharex=True, squeeze=False)
    hours = report["settings"]["hours"]
    for ax, row in zip(axes[:, 0], rows, strict=True):
        samples = np.asarray(row["samples"] or [[0, np.nan]], dtype=float)
        ax.plot(samples[:, 0], samples[:, 1], color="0.4", lw=0.8, label="true intensity (idle)")
        for t in row["training_rows"]:
            if t["start_h"] is None:
                continue
            colour = "tab:blue" if t["kind"] == "train" else "tab:purple"
            ax.axvspan(t["start_h"], t["end_h"] if t["end_h"] is not None else hours, color=colour, alpha=0.15, lw=0)
            promotion = t.get("promotion") or {}
            if t["kind"] == "train" and promotion:
                marker_y = 1.08
                ax.plot([t["end_h"]], [marker_y], marker="^" if promotion.get("promoted") else "v",
                        color="tab:green" if promotion.get("promoted") else "tab:red", ms=8, clip_on=False)
        for c in row["correction_rows"]:
            y = c["true_final_intensity"] if c["true_final_intensity"] is not None else 0.0
            ax.scatter([c["end_h"]], [y], s=8 * math.sqrt(max(c["machine_time"], 1)), alpha=0.7,
                       color="tab:green" if c["confirmed_true"] else "tab:red", zorder=3)
        rate = row["confirmed_true_success_rate"]
        ax.set_title(f"{row['name']}: {row['corrections']} corrections, confirmed true "
                     f"{'-' if rate is None else f'{rate:.2f}'}, median machine time {row['median_machine_time']}, "
                     f"re-training steps {row['training_real_steps']}", fontsize=9)
        ax.axhline(0.95, color="tab:orange", lw=0.6, ls="--")
        ax.set_ylim(0, 1.15)
        ax.set_ylabel("intensity")
    axes[-1, 0].set_xlabel("shift time (simulated hours)")
    axes[-1, 0].set_xlim(0, hours)
    command = report["command"]
    cut = command.find(" --verify-episodes")
    fig.suptitle(command if cut < 0 else f"{command[:cut]}\n{command[cut + 1:]}", fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _pipeline_step(run: Any) -> Any:
    return verify_options(run).pipeline if run.kind == "verify" else None


def _role(run: Any) -> str | None:
    """candidate / incumbent: a verification the re-training pipeline made."""
    step = _pipeline_step(run)
    return step.role if step is not None else None


def _pipeline_train_run(run: Any) -> int | None:
    step = _pipeline_step(run)
    return step.train_run if step is not None else None

