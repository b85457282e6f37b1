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

With Redis (`serve --workers N`, several API hosts) there is one sampler per machine across processes,
not one per process: the samplers of a machine share a lease (`RedisShare`, a key with a PX expiry that
its holder renews each tick). The holder alone samples (the holder lookup, the run's transitions or the
machine read) and appends to a Redis stream; every process, the holder included, takes its view from
that stream, so all of them show the same readings (a page whose polls land on different workers would
otherwise get two interleaved series at twice the rate) and a real machine is read once per period,
whatever N is. A holder that stops (nobody looked at it for `idle_stop_s`) releases the lease; one that
dies loses it after `lease_s`, and the next watched process takes over, continuing from the transitions
the stream already has. If Redis does not answer, a process samples on its own (as without Redis) until
it does.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import json
import logging
import math
import os
import threading
import time
import uuid
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any

import redis
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, sessionmaker

from machine_interface.config import AnyMachineConfig
from machine_interface.protocol import ObjectiveReading
from machine_interface.success import SuccessRule
from service.db.models import ACTIVE_STATUSES, Run, TransitionRow
from service.loops import TickGuard, one_line
from service.machine_state import read_machine
from service.runs.line import uses_machine
from service.runs.read import describe, preempted_by, waiting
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
                 period_s: float = PERIOD_S, keep_s: float = KEEP_S, idle_stop_s: float = IDLE_STOP_S,
                 share: RedisShare | None = None) -> None:
        self.config, self.engine, self.sessions, self.share = config, engine, sessions, share
        self.period_s, self.keep_s, self.idle_stop_s = period_s, keep_s, idle_stop_s
        self.rule = SuccessRule(config.success)
        self.window = config.window()
        self.samples: deque[Sample] = deque()
        self.machine_reads = 0  # reads this sampler made itself (none while a run holds the machine)
        self.holder: dict[str, Any] | None = None  # the run that holds the machine, in words
        self.error: str | None = None  # why the last tick failed, if it did
        self.last_tick: float | None = None
        self._last_transition: int | None = None  # newest transition id taken into the view
        self._stream_id = "0-0"  # newest entry of the shared stream taken into the view (with a share)
        self.leading = share is None  # whether this process samples the machine (see the module's docstring)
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
        # a tick's own failures are kept for the view; anything else it raises is logged and backed off, so
        # the sampler goes on (service.loops)
        guard = TickGuard(f"live view of {self.config.name}", log)
        try:
            while True:
                guard.run(self.tick)
                if self._stop.wait(guard.delay(self.period_s)) or time.monotonic() - self._looked > self.idle_stop_s:
                    return
        finally:
            if self.share is not None and self.leading:
                with contextlib.suppress(redis.RedisError):  # else the lease runs out by itself
                    self.share.release()

    def tick(self) -> None:
        """One tick: sample (or take a run's new transitions), or, with a share that another process leads,
        take what it sampled; a failure is kept for the view, never raised."""
        if self.share is not None:
            try:
                self._shared_tick(self.share)
                return
            except redis.RedisError as exc:
                log.warning("live view of %s: Redis: %s; sampling here", self.config.name, exc)
                self.leading = True
        new, holder, error = self._sample()
        self._keep(new, holder, error, time.time())

    def _shared_tick(self, share: RedisShare) -> None:
        self.leading = share.lead()
        if self.leading:
            new, holder, error = self._sample()
            try:
                share.publish(new, {"holder": holder, "error": error, "last_tick": time.time(),
                                    "last_transition": self._last_transition})
            except redis.RedisError as exc:  # keep this tick's sample here rather than read the machine again
                log.warning("live view of %s: Redis: %s; kept here", self.config.name, exc)
                self._keep(new, holder, error, time.time())
                return
        entries, meta = share.fetch(self._stream_id)
        if entries:
            self._stream_id = entries[-1][0]
        meta = meta or {}
        if not self.leading and meta.get("last_transition") is not None:
            self._last_transition = meta["last_transition"]  # a later lead goes on from there, no repeats
        self._keep([sample for _, sample in entries if sample is not None], meta.get("holder"), meta.get("error"),
                   meta.get("last_tick"))

    def _sample(self) -> tuple[list[Sample], dict[str, Any] | None, str | None]:
        """The holder and the new samples: the run's transitions, or one read of the machine."""
        try:
            with self.sessions() as session:
                run = self._holder(session)
                holder = None if run is None else {"id": run.id, "kind": run.kind, "algorithm": run.algorithm,
                                                   "status": run.status, "text": describe(session, run)}
                new = self._from_run(session, run) if run is not None else None
            if new is None:
                new = [self._read()]
            return new, holder, None
        except Exception as exc:  # a database or machine hiccup: the view says so and goes stale
            first = str(exc).splitlines()[0] if str(exc) else ""
            error = f"{type(exc).__name__}: {first}"
            log.warning("live view of %s: %s", self.config.name, error)
            return [], self.holder, error

    def _keep(self, new: list[Sample], holder: dict[str, Any] | None, error: str | None,
              ticked: float | None) -> None:
        cutoff = time.time() - self.keep_s
        with self._guard:
            self.samples.extend(new)
            while self.samples and self.samples[0].time < cutoff:
                self.samples.popleft()
            self.holder, self.error, self.last_tick = holder, error, ticked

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


class RedisShare:
    """One machine's sampler lease, sample stream and latest tick across processes (see the module's
    docstring). Keys: `{prefix}:live:{machine}:lease|stream|meta`; the stream and the meta expire
    `keep_s` after the last tick, so a machine nobody watches leaves nothing behind."""

    _LEAD = """
    local holder = redis.call('GET', KEYS[1])
    if holder == ARGV[1] then redis.call('PEXPIRE', KEYS[1], ARGV[2]) return 1 end
    if not holder then redis.call('SET', KEYS[1], ARGV[1], 'PX', ARGV[2]) return 1 end
    return 0
    """
    _RELEASE = """
    if redis.call('GET', KEYS[1]) == ARGV[1] then return redis.call('DEL', KEYS[1]) end
    return 0
    """

    def __init__(self, client: redis.Redis, prefix: str, machine: str, lease_s: float,
                 keep_s: float = KEEP_S) -> None:
        self.client, self.lease_ms, self.keep_s = client, max(1, int(lease_s * 1000)), keep_s
        base = f"{prefix}:live:{machine}"
        self.lease_key, self.stream_key, self.meta_key = f"{base}:lease", f"{base}:stream", f"{base}:meta"
        self.token = f"{os.getpid()}:{uuid.uuid4().hex[:12]}"
        self._lead = client.register_script(self._LEAD)
        self._release = client.register_script(self._RELEASE)

    def lead(self) -> bool:
        """Take the lease or renew it; True while this process holds it."""
        return bool(self._lead(keys=[self.lease_key], args=[self.token, self.lease_ms]))

    def release(self) -> None:
        self._release(keys=[self.lease_key], args=[self.token])

    def publish(self, samples: list[Sample], meta: dict[str, Any]) -> None:
        keep_ms = int(self.keep_s * 1000)
        cutoff = str(int(time.time() * 1000) - keep_ms)
        pipe = self.client.pipeline()
        for sample in samples:
            pipe.xadd(self.stream_key, {"s": json.dumps(asdict(sample))}, minid=cutoff, approximate=True)
        pipe.pexpire(self.stream_key, keep_ms)
        pipe.set(self.meta_key, json.dumps(meta), px=keep_ms)
        pipe.execute()

    def fetch(self, after: str) -> tuple[list[tuple[str, Sample | None]], dict[str, Any] | None]:
        """The stream's entries after id `after` (all kept ones from "0-0") and the latest tick's meta. An entry
        that is not a sample of this version (another version of the API wrote it during a rolling upgrade)
        is None, logged: the view goes on past it rather than stop at it every tick."""
        pipe = self.client.pipeline()
        pipe.xrange(self.stream_key, min=f"({after}", max="+")
        pipe.get(self.meta_key)
        entries, meta = pipe.execute()
        out: list[tuple[str, Sample | None]] = []
        for entry_id, fields in entries:
            key = entry_id.decode() if isinstance(entry_id, bytes) else str(entry_id)
            try:
                sample: Sample | None = Sample(**json.loads(fields[b"s"] if b"s" in fields else fields["s"]))
            except (KeyError, TypeError, ValueError) as exc:
                log.warning("live view: entry %s of %s is not a sample (%s); skipped", key, self.stream_key,
                            one_line(exc))
                sample = None
            out.append((key, sample))
        return out, json.loads(meta) if meta else None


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

