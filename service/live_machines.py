"""The live machines view: each machine's recent setting and intensity, sampled once for every viewer.

One `MachineSampler` per machine per API process, whatever the number of pages that watch it: a
viewer's poll reads the sampler's memory, never the machine. The sampler ticks every `period_s`
while someone has looked within `idle_stop_s`, then stops (no viewer, no machine time):
- while a run holds the machine (its lease), the run's own recorded transitions are the readings
  (read-back setting, intensity, shots): the view makes no extra machine read beside a run;
- otherwise it reads the machine itself (read-only: actuators, one objective reading), as
  `GET /machines/{name}/state` does.
Each sample carries the success rule's lower confidence bound from its shots (machine_interface.success):
when that bound is above the threshold, the reading alone would be confirmed. A view whose newest sample
is older than `stale_after_s` is stale (a run between slow steps, a paused run, a read that failed).
"""

from __future__ import annotations

import datetime as dt
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from machine_interface.config import AnyMachineConfig
from machine_interface.protocol import ObjectiveReading
from machine_interface.success import SuccessRule
from service.db.models import ACTIVE_STATUSES, Run, TransitionRow
from service.jobs import uses_machine
from service.machine_state import read_machine
from service.run_summary import describe, preempted_by, waiting
from service.store import unpack

log = logging.getLogger("beamtune.live")

PERIOD_S = 1.0  # a change reaches the page (which polls every second) within ~2 s
KEEP_S = 300.0  # the strip chart's last five minutes
IDLE_STOP_S = 30.0  # a sampler nobody looked at for this long stops reading the machine
MAX_ROWS = 500  # transitions taken per tick from a run that writes fast


@dataclass(frozen=True)
class Sample:
    time: float  # epoch seconds of the reading
    raw: list[float]  # the actuators' read-back
    state: list[float]  # normalised to the window
    intensity: float | None  # / reference intensity; None while the beam is off
    bound: float | None  # the success rule's lower confidence bound of this reading, / reference intensity
    source: str  # "run" (a run's own transition) or "sampler" (read while idle)
    run_id: int | None = None


class MachineSampler:
    """The one reader of a machine's live view in this process (see the module's docstring)."""

    def __init__(self, config: AnyMachineConfig, engine: Engine, sessions: sessionmaker[Session],
                 period_s: float = PERIOD_S, keep_s: float = KEEP_S, idle_stop_s: float = IDLE_STOP_S) -> None:
        self.config, self.engine, self.sessions = config, engine, sessions
        self.period_s, self.keep_s, self.idle_stop_s = period_s, keep_s, idle_stop_s
        self.rule = SuccessRule(config.success)
        self.window = config.window()
        self.samples: deque[Sample] = deque()
        self.machine_reads = 0  # reads this sampler made itself (none while a run holds the machine)
        self.holder: dict[str, Any] | None = None  # the run that holds the machine, in words
        self.error: str | None = None  # why the last tick failed, if it did
        self.last_tick: float | None = None
        self._last_transition: int | None = None  # newest transition id taken into the view
        self._guard = threading.Lock()
        self._looked = time.monotonic()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()

    # -- viewers ---------------------------------------------------------------------------------
    def view(self, since: float | None = None) -> dict[str, Any]:
        """What a viewer sees now; starts the sampler if it was not running (the first tick at once)."""
        self._looked = time.monotonic()
        with self._guard:
            if self._thread is None or not self._thread.is_alive():
                self._stop.clear()
                self._thread = threading.Thread(target=self._loop, name=f"sampler-{self.config.name}", daemon=True)
                self._thread.start()
            samples = [s for s in self.samples if since is None or s.time > since]
            latest = self.samples[-1] if self.samples else None
            holder, error, ticked = self.holder, self.error, self.last_tick
        age = None if latest is None else max(0.0, time.time() - latest.time)
        return {
            "name": self.config.name, "threshold": self.config.threshold, "holder": holder, "error": error,
            "latest": asdict(latest) if latest else None, "age_s": age,
            "stale": latest is None or age is None or age > self.stale_after_s,
            "stale_after_s": self.stale_after_s, "period_s": self.period_s, "sampled_at": ticked,
            "samples": [asdict(s) for s in samples], "machine_reads": self.machine_reads,
        }

    @property
    def stale_after_s(self) -> float:
        return 3 * self.period_s

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5)

    # -- sampling --------------------------------------------------------------------------------
    def _loop(self) -> None:
        while True:
            self.tick()
            if self._stop.wait(self.period_s) or time.monotonic() - self._looked > self.idle_stop_s:
                return

    def tick(self) -> None:
        """One sample (or a run's new transitions); a failure is kept for the view, never raised."""
        try:
            with self.sessions() as session:
                run = self._holder(session)
                holder = None if run is None else {"id": run.id, "kind": run.kind, "algorithm": run.algorithm,
                                                   "status": run.status, "text": describe(session, run)}
                new = self._from_run(session, run) if run is not None else None
            if new is None:
                new = [self._read()]
            error = None
        except Exception as exc:  # a database or machine hiccup: the view says so and goes stale
            first = str(exc).splitlines()[0] if str(exc) else ""
            new, holder, error = [], self.holder, f"{type(exc).__name__}: {first}"
            log.warning("live view of %s: %s", self.config.name, error)
        cutoff = time.time() - self.keep_s
        with self._guard:
            self.samples.extend(new)
            while self.samples and self.samples[0].time < cutoff:
                self.samples.popleft()
            self.holder, self.error, self.last_tick = holder, error, time.time()

    def _holder(self, session: Session) -> Run | None:
        """The run that holds the machine now (claimed and past the lock), if any."""
        for run in session.scalars(select(Run).where(Run.machine == self.config.name,
                                                     Run.status.in_(ACTIVE_STATUSES)).order_by(Run.id)).all():
            if uses_machine(run) and not waiting(session, run) and preempted_by(run) is None:
                return run
        return None

    def _from_run(self, session: Session, run: Run) -> list[Sample]:
        """The holder's transitions since the last tick: its own readings, no machine read."""
        query = select(TransitionRow).where(TransitionRow.run_id == run.id)
        if self._last_transition is not None:
            query = query.where(TransitionRow.id > self._last_transition)
        else:  # a run first seen: its recent steps only
            query = query.where(TransitionRow.time >= _utc_from(time.time() - self.keep_s))
        rows = session.scalars(query.order_by(TransitionRow.id.desc()).limit(MAX_ROWS)).all()[::-1]
        if rows:
            self._last_transition = rows[-1].id
        out = []
        for row in rows:
            raw = unpack(row.raw_actuators) if row.raw_actuators is not None else None
            if raw is None or row.intensity is None:
                continue
            shots = tuple(float(v) for v in unpack(row.shots)) if row.shots is not None else ()
            out.append(Sample(time=_epoch(row.time), raw=[float(v) for v in raw],
                              state=[float(v) for v in self.window.to_state(raw)], intensity=float(row.intensity),
                              bound=self._bound(float(row.intensity), shots), source="run", run_id=run.id))
        return out

    def _read(self) -> Sample:
        """One look at the machine (service.machine_state.read_machine: a simulator is observed, one SELECT
        and no write; a real machine is read)."""
        try:
            readout = read_machine(self.config, self.engine, beam=False)
        finally:
            self.machine_reads += 1
        raw, reading = readout.raw, readout.reading
        intensity = bound = None
        if reading is not None:
            intensity = float(reading.value / self.config.reference_intensity)
            bound = self._bound(intensity, tuple(reading.shots))
        return Sample(time=time.time(), raw=[float(v) for v in raw],
                      state=[float(v) for v in self.window.to_state(raw)], intensity=intensity, bound=bound,
                      source="sampler")

    def _bound(self, intensity: float, shots: tuple[float, ...]) -> float | None:
        """The rule's lower bound on the intensity from this one reading (None: one reading cannot bound it)."""
        reference = self.config.reference_intensity
        reading = ObjectiveReading(value=intensity * reference, shots=shots)
        if self.rule.exact(reading):
            return intensity
        lower = self.rule.estimate([reading], list(shots)).lower
        return float(lower / reference) if math.isfinite(lower) else None


def _epoch(value: dt.datetime) -> float:
    """SQLite hands back naive datetimes; they were stored in UTC."""
    return (value if value.tzinfo else value.replace(tzinfo=dt.UTC)).timestamp()


def _utc_from(epoch: float) -> dt.datetime:
    return dt.datetime.fromtimestamp(epoch, dt.UTC)


class Samplers:
    """The samplers of this process, one per machine, made on the first look at it."""

    def __init__(self, make: Callable[[str], MachineSampler]) -> None:
        self._make = make
        self._samplers: dict[str, MachineSampler] = {}
        self._guard = threading.Lock()

    def get(self, name: str) -> MachineSampler:
        with self._guard:
            if name not in self._samplers:
                self._samplers[name] = self._make(name)
            return self._samplers[name]

    def stop(self) -> None:
        with self._guard:
            samplers = list(self._samplers.values())
        for sampler in samplers:
            sampler.stop()

