"""The one place that decides what may be written to a machine, and what a run may do.

Every consumer (the gymnasium env, the classical optimisers, the service) reaches a
machine only through `SafeMachine`: set-points are clipped to the hard raw limits and
to the maximal step per write, and large moves are ramped in steps of at most that size.

On top of that, for every backend alike (`SafetyPolicy` holds the settings):
- a *run* saves the setting it started from; on cancel, failure or abort the machine is
  restored to it, sent to the best setting seen, or held (`on_abort`);
- beam unavailable pauses the run (state "paused" with the reason), polls until the beam
  returns, waits the settle time and measures again; after a timeout the run aborts;
- an intensity below a floor (a fraction of the run's starting intensity) aborts;
- a read-back that differs from the command (stale) is re-read after a wait, up to a
  limit, and every such event is counted;
- at the end of a correction, `dial_in()` returns to the best setting if the final one
  is worse by more than a tolerance, and measures once more;
- a verification or training that ran to its end leaves the machine as it found it
  (`leave_as_found`, `on_end`: its start setting by default, or its best confirmed setting),
  unless another writer had the machine meanwhile (a pre-empting correction: the setting it
  left is not this run's to undo);
- every write passes the run's `WriteGuard` (the service's fencing token) immediately
  before it reaches the backend; a refused write ends the run without any restoring move;
- each write stays within `max_step` of the last command *and* of the latest read-back that
  placed the machine at the last command or the one before (a lagging read-back cannot add up
  to a double step, and one write behind it still lets a ramp go on); a read-back that neither explains
  is someone else's move: the run stops with `MovedFromOutside` and restores nothing;
- a start outside the limits is reported and ramped into them in max-step writes (or
  refused, `outside_limits = "refuse"`); audit rows carry the real old setting.
"""

from __future__ import annotations

import collections
import contextlib
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from machine_interface.errors import BeamUnavailable, FencedOut, LimitViolation, MachineError, MovedFromOutside
from machine_interface.protocol import ActuatorSpec, FloatArray, Machine, ObjectiveReading
from machine_interface.success import Confirmation, SuccessConfig, SuccessRule

WriteListener = Callable[[FloatArray, FloatArray], None]
StateListener = Callable[[str, "str | None"], None]
WindowMode = Literal["reference", "current"]
OnAbort = Literal["restore_start", "go_to_best", "hold"]
OnEnd = Literal["restore_start", "go_to_best", "stay"]
OutsideLimits = Literal["ramp_in", "refuse"]
RECENT_COMMANDS = 64  # commands a stale read-back may still repeat (an episode and its reset ramp)
# Errors after which the run must not move the machine again (no restore, no dial-in).
HANDS_OFF = (FencedOut, MovedFromOutside)


class WriteGuard(Protocol):
    """Decides, immediately before each backend write, whether this run may write now.

    `guarded(old, new)` raises `FencedOut` to refuse; otherwise the backend write runs inside
    the context, and the guard may record it (the service writes the audit row there)."""

    def guarded(self, old: FloatArray, new: FloatArray) -> AbstractContextManager[None]: ...


class RunAborted(MachineError):
    """A critical constraint ended the run; `on_abort` has already been applied."""


class SafetyPolicy(BaseModel):
    """What the safety layer does beyond limits: pauses, aborts, read-back checks."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    on_abort: OnAbort = Field("restore_start", description="what an aborted, cancelled or failed run leaves behind")
    on_end: OnEnd = Field("restore_start", description="what a verification or training that ran to its end leaves "
                          "behind: its start setting, its best confirmed setting (go_to_best), or its last (stay)")
    floor: float | None = Field(None, ge=0, lt=1, description="abort when I < floor * the run's starting I")
    beam_wait_timeout_s: float = Field(600.0, ge=0, description="abort when the beam stays off this long")
    beam_poll_s: float = Field(1.0, ge=0, description="interval of beam-availability polls while paused")
    beam_settle_s: float = Field(0.0, ge=0, description="wait after the beam is back before measuring")
    readback_tolerance: float = Field(2.0, ge=0, description="raw counts a read-back may differ from the command")
    readback_retries: int = Field(3, ge=0, description="re-reads of a stale read-back before accepting it")
    readback_wait_s: float = Field(0.25, ge=0, description="wait before each re-read of a stale read-back")
    dial_in_tolerance: float = Field(0.05, ge=0, description="go back to the best setting if final I is lower by more")
    outside_limits: OutsideLimits = Field(
        "ramp_in", description="a run that starts outside the limits: ramp into them in max-step writes, or refuse"
    )
    moved_tolerance: float = Field(
        0.1, gt=0, le=1,
        description="fraction of max_step a read-back may lie outside the span of recent commands before the run "
                    "stops as moved from outside",
    )
    # The one confirmation rule (machine_interface.success): success, dial-in and the floor use it.
    success: SuccessConfig = Field(default_factory=SuccessConfig, description="how a success is confirmed")


@dataclass
class RunRecord:
    """What the safety layer knows about the run in progress (or the last one)."""

    start_setting: FloatArray
    start_intensity: float | None = None
    best_intensity: float = -np.inf
    best_setting: FloatArray | None = None
    state: str = "running"  # running | paused | aborted | finished
    reason: str | None = None
    pauses: int = 0
    aborted_with: OnAbort | None = None
    restore_error: str | None = None
    start_outside_limits: bool = False
    restored_to: FloatArray | None = None  # where an abort's restore, or the end's (`left_with`), left the machine
    left_with: str | None = None  # what `leave_as_found` did at the run's end ("restore_start", ... or why not)
    lent: bool = False  # another run had the machine during this one (a pre-empting correction)
    # The best setting judged on confirmed readings (several readings at one setting, or one exact
    # reading), not on the single highest noisy one: what dial-in goes back to.
    best_confirmed_intensity: float | None = None
    best_confirmed_setting: FloatArray | None = None
    confirmations: int = 0  # confirmation attempts (a reading crossed the threshold)

    def to_dict(self) -> dict[str, Any]:
        return {
            "best_confirmed_intensity": self.best_confirmed_intensity,
            "best_confirmed_setting": None if self.best_confirmed_setting is None
            else self.best_confirmed_setting.tolist(),
            "confirmations": self.confirmations,
            "start_setting": self.start_setting.tolist(),
            "start_outside_limits": self.start_outside_limits,
            "restored_to": None if self.restored_to is None else self.restored_to.tolist(),
            "left_with": self.left_with,
            "lent": self.lent,
            "start_intensity": self.start_intensity,
            "best_intensity": None if self.best_setting is None else float(self.best_intensity),
            "best_setting": None if self.best_setting is None else self.best_setting.tolist(),
            "state": self.state,
            "reason": self.reason,
            "pauses": self.pauses,
            "aborted_with": self.aborted_with,
            "restore_error": self.restore_error,
        }


@dataclass
class ReadbackStats:
    """How often a read-back disagreed with the command (stale), and how it ended."""

    checks: int = 0
    stale: int = 0  # checks whose first read-back was stale
    rereads: int = 0
    unresolved: int = 0  # still stale after every re-read

    def to_dict(self) -> dict[str, Any]:
        fraction = self.stale / self.checks if self.checks else 0.0
        return {"checks": self.checks, "stale": self.stale, "rereads": self.rereads,
                "unresolved": self.unresolved, "stale_fraction": fraction}


@dataclass
class DialInReport:
    """The end of a correction: did it go back to the best setting, and what it measured there."""

    moved_to_best: bool
    final_intensity: float
    best_intensity: float
    final_setting: list[float] = field(default_factory=list)
    confirmation: Confirmation | None = None  # the verdict of the success rule at the final setting
    true_final_intensity: float | None = None  # simulators only: the truth at the setting left behind

    @property
    def confirmed(self) -> bool:
        return self.confirmation is not None and self.confirmation.confirmed


def check_hard_limits(
    actuators: Sequence[ActuatorSpec], values: FloatArray, current: Callable[[], FloatArray] | None = None
) -> FloatArray:
    """The adapters' last line of defence behind `SafeMachine`: refuse (never clip) a set-point
    outside the hard limits, in case anything bypasses the safety layer.

    The one exception is the safety layer's ramp into the limits from a start outside them: a
    set-point outside passes when it lies between the present setting (`current()`, read only
    then) and the limit, at most one max step from the present setting."""
    values = np.asarray(values, dtype=np.float64)
    if values.shape != (len(actuators),):
        raise LimitViolation(f"expected {len(actuators)} set-points, got shape {values.shape}")
    present: FloatArray | None = None
    for i, (spec, value) in enumerate(zip(actuators, values, strict=True)):
        if not np.isfinite(value):
            raise LimitViolation(f"{spec.name}: {value} is not a finite set-point")
        if spec.lower <= value <= spec.upper:
            continue
        if current is not None and present is None:
            present = np.asarray(current(), dtype=np.float64)
        if present is not None:
            limit = spec.lower if value < spec.lower else spec.upper
            toward = min(present[i], limit) <= value <= max(present[i], limit)
            if toward and abs(value - present[i]) <= spec.max_step + 1e-9:
                continue
        raise LimitViolation(f"{spec.name}: {value} outside the hard limits [{spec.lower}, {spec.upper}]")
    return values


class Window:
    """Maps raw actuator values to the normalised state in [0, 1] and back.

    raw = reference - half_range + 2 * half_range * s.
    """

    def __init__(self, reference: Sequence[float], half_range: float | Sequence[float]) -> None:
        self.reference = np.asarray(reference, dtype=np.float64)
        self.half_range = np.broadcast_to(np.asarray(half_range, dtype=np.float64), self.reference.shape).copy()
        if np.any(self.half_range <= 0):
            raise ValueError("half_range must be positive")

    def to_raw(self, state: FloatArray) -> FloatArray:
        return self.reference - self.half_range + 2.0 * self.half_range * np.asarray(state, dtype=np.float64)

    def to_state(self, raw: FloatArray) -> FloatArray:
        return (np.asarray(raw, dtype=np.float64) - self.reference + self.half_range) / (2.0 * self.half_range)

    def delta_to_raw(self, delta: FloatArray) -> FloatArray:
        return 2.0 * self.half_range * np.asarray(delta, dtype=np.float64)


class SafeMachine:
    """A `Machine` that can never be driven outside its limits, whoever asks.

    `limits` are hard raw bounds per actuator (intersected with the backend's own);
    `max_step` is the largest change of any actuator in one write.
    """

    def __init__(
        self,
        machine: Machine,
        limits: Sequence[tuple[float, float]] | None = None,
        max_step: float | Sequence[float] | None = None,
        policy: SafetyPolicy | None = None,
    ) -> None:
        self.inner = machine
        self.policy = policy if policy is not None else SafetyPolicy()
        specs = machine.actuators
        lower = np.array([spec.lower for spec in specs], dtype=np.float64)
        upper = np.array([spec.upper for spec in specs], dtype=np.float64)
        if limits is not None:
            if len(limits) != len(specs):
                raise ValueError(f"{len(limits)} limit pairs given for {len(specs)} actuators")
            lower = np.maximum(lower, [lo for lo, _ in limits])
            upper = np.minimum(upper, [hi for _, hi in limits])
        if np.any(lower > upper):
            raise ValueError("a lower limit lies above its upper limit")
        self.lower, self.upper = lower, upper
        step = np.array([spec.max_step for spec in specs], dtype=np.float64)
        if max_step is not None:
            step = np.minimum(step, np.broadcast_to(np.asarray(max_step, dtype=np.float64), step.shape))
        if np.any(step <= 0):
            raise ValueError("max_step must be positive")
        self.max_step = step
        self.listeners: list[WriteListener] = []
        self.last_command: FloatArray | None = None
        self.writes = 0
        self.last_reading: ObjectiveReading | None = None  # a frozen sensor repeats it (MachineEnv)
        self.attempts = 0  # confirmation attempts of the present correction (`restart_confirmations`)
        self.clipped_writes = 0  # requests that asked for more than the limits allow
        self.state_listeners: list[StateListener] = []
        self.run_record: RunRecord | None = None
        self.readback = ReadbackStats()
        self.pauses = 0  # beam pauses over the machine's life; the env compares it per step
        self._checked_command: FloatArray | None = None  # command whose read-back was already checked
        self._restoring = False
        self.write_guard: WriteGuard | None = None
        self._fresh: FloatArray | None = None  # the latest read-back agreeing with the last command or the one before
        self._previous_command: FloatArray | None = None  # the command before the last one
        self._adopted: FloatArray | None = None  # the first read-back, until one of our writes reads back
        # Settings the machine may be at: the last agreeing read-back and every command since it.
        self._positions: collections.deque[FloatArray] = collections.deque(maxlen=RECENT_COMMANDS)

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return tuple(
            ActuatorSpec(spec.name, float(lo), float(hi), float(step))
            for spec, lo, hi, step in zip(self.inner.actuators, self.lower, self.upper, self.max_step, strict=True)
        )

    def adopt_current(self) -> FloatArray:
        """Take the machine's present read-back as the last command: another writer moved it with this
        run's consent (a run that pre-empted it, under its own lease and fencing token), so the next step
        is measured from there and the move is not mistaken for one from outside. That setting is also
        what an abort of this run now returns to: it is the pre-empting correction's result, which a
        training cancelled or failing later must not undo (its best setting predates it and is dropped)."""
        self.last_command = None
        current = self.current_command()
        if self.run_record is not None:
            self.run_record.start_setting = current.copy()
            self.run_record.best_setting = None
            self.run_record.lent = True
        return current

    def reseed(self, seed: int | None) -> None:
        """Forward a seed to simulated backends; real machines ignore it. A private simulator goes back
        to its reference (the last command is void); a shared one only restarts its random streams
        (`reseed_moves` False: the machine stays where it is, and so does the last command)."""
        reseed = getattr(self.inner, "reseed", None)
        if callable(reseed):
            reseed(seed)
            if getattr(self.inner, "reseed_moves", True):
                self.last_command = None

    def safe_target(self, values: FloatArray) -> FloatArray:
        """The set-point a write of `values` would really send: inside the limits, and within
        `max_step` of the last command and of the latest read-back. From a start outside the
        limits it is one max-step move toward them (never a jump to the nearest limit)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != self.lower.shape:
            raise LimitViolation(f"expected {self.lower.size} set-points, got shape {values.shape}")
        if not np.all(np.isfinite(values)):
            raise LimitViolation(f"set-points must be finite numbers, got {values.tolist()}")
        current = self.current_command()
        low, high = current - self.max_step, current + self.max_step
        fresh = self._fresh  # where a read-back last confirmed the machine was
        if fresh is not None:
            slack = self.policy.readback_tolerance
            low = np.maximum(low, fresh - self.max_step - slack)
            high = np.minimum(high, fresh + self.max_step + slack)
            if np.any(low > high):
                raise MovedFromOutside(
                    f"the machine was moved from outside: its last confirmed setting {fresh.tolist()} is more than "
                    f"a step from the command {current.tolist()}"
                )
        # Outside the limits, only a move toward them is allowed (never further out, never a jump in).
        inside = np.clip(values, np.minimum(self.lower, current), np.maximum(self.upper, current))
        return np.clip(inside, low, high)

    def write_actuators(self, values: FloatArray) -> None:
        if not self._restoring and (self.run_record is None or self.run_record.state in ("aborted", "finished")):
            self.begin_run()  # every run saves where it started, even one nobody announced
        if self.last_command is not None:
            self.read_actuators()  # a fresh read-back: the step's second anchor, and a check for outside moves
        target = self.safe_target(values)
        if not np.allclose(target, values):
            self.clipped_writes += 1
        old = self.current_command()
        self._previous_command = old
        guard = self.write_guard.guarded(old, target) if self.write_guard is not None else contextlib.nullcontext()
        with guard:  # the fencing check sits immediately before the backend write
            self.inner.write_actuators(target)
        self.last_command = target
        self._checked_command = None
        self._positions.append(target)
        self.writes += 1
        for listener in self.listeners:
            listener(old, target)

    def move_to(self, values: FloatArray) -> int:
        """Ramp to `values` (clipped to the limits) in writes of at most `max_step`; returns the count.

        A write that a lagging read-back held short is repeated (at most a few times per planned
        write), so a ramp never outruns the machine."""
        goal = np.clip(np.asarray(values, dtype=np.float64), self.lower, self.upper)
        if not np.all(np.isfinite(goal)):
            raise LimitViolation(f"set-points must be finite numbers, got {np.asarray(values).tolist()}")
        distance = np.abs(goal - self.current_command())
        count = int(np.max(np.ceil(distance / self.max_step - 1e-9))) if distance.size else 0
        start = self.current_command()
        writes = 0
        for k in range(1, count + 1):
            waypoint = start + (goal - start) * k / count
            for _ in range(4):  # each try is bounded by where the read-back says the machine is
                self.write_actuators(waypoint)
                writes += 1
                if np.allclose(self.current_command(), waypoint):
                    break
        return writes

    def current_command(self) -> FloatArray:
        """The last set-point sent, or the read-back if nothing was sent yet (as it is, even
        outside the limits: the next write's step is measured from where the machine really is)."""
        if self.last_command is None:
            raw = np.asarray(self.inner.read_actuators(), dtype=np.float64)
            self.last_command, self._fresh, self._previous_command = raw, raw, None
            self._positions.clear()
            self._positions.append(raw)
            self._checked_command = raw
            # Until a read-back agrees with one of our own writes, the adopted read-back may itself be
            # stale (the setting before it came from another run or process): a step around it is explained.
            self._adopted = raw
        return self.last_command.copy()

    def read_actuators(self) -> FloatArray:
        """The read-back; the first one after a write is checked against the command, and any
        read-back that no recent command explains stops the run (moved from outside)."""
        raw = np.asarray(self.inner.read_actuators(), dtype=np.float64)
        command = self.last_command
        if command is None:
            return raw
        if self._checked_command is not command:
            self._checked_command = command
            raw = self._check_stale(raw, command)
        self._check_explained(raw)
        if self._agrees(raw, command):
            self._fresh = raw
            if command is not self._adopted:
                self._adopted = None  # synced: our own command read back
        elif self._previous_command is not None and self._agrees(raw, self._previous_command):
            # A read-back one write behind (FERMI's stale read-backs: the previous command) still places the
            # machine at the command before: the next write may go one step from there. Anchored only on
            # agreeing read-backs, a burst of them would hold every write of the burst at the last one that
            # agreed (the FERMI twin: 30 % stale, in bursts of ~4 writes: benchmarks/decisions/009-fermi-twin.md;
            # the anchor: benchmarks/decisions/022-readback-anchor-and-metrpo-final-approach.md).
            self._fresh = raw
        return raw

    def _check_stale(self, raw: FloatArray, command: FloatArray) -> FloatArray:
        self.readback.checks += 1
        if self._agrees(raw, command):
            return raw
        self.readback.stale += 1
        for _ in range(self.policy.readback_retries):
            if self.policy.readback_wait_s:
                time.sleep(self.policy.readback_wait_s)
            self.readback.rereads += 1
            raw = np.asarray(self.inner.read_actuators(), dtype=np.float64)
            if self._agrees(raw, command):
                return raw
        self.readback.unresolved += 1
        return raw

    def _check_explained(self, raw: FloatArray) -> None:
        """A read-back must be one of the recent commands (a stale read-back, however old: July 2020's
        resets read back the previous episode's end) or lie between the last two (a piezo on its way),
        up to `moved_tolerance` of a step. Anything else is someone else's move."""
        if not self._positions:
            return
        slack = np.maximum(self.policy.moved_tolerance * self.max_step, self.policy.readback_tolerance)
        recent = np.vstack(self._positions)
        if np.any(np.all(np.abs(recent - raw) <= slack, axis=1)):
            return
        moving = recent[-2:]
        if np.all(raw >= moving.min(axis=0) - slack) and np.all(raw <= moving.max(axis=0) + slack):
            return
        if self._adopted is not None and np.all(np.abs(raw - self._adopted) <= self.max_step + slack):
            return
        reason = (f"the machine was moved from outside: read-back {np.round(raw, 3).tolist()} is neither the command "
                  f"{np.round(recent[-1], 3).tolist()} nor an earlier one")
        if self.run_record is not None and self.run_record.state in ("running", "paused"):
            self._set_state(self.run_record, "aborted", reason)
            self.run_record.aborted_with = "hold"
        raise MovedFromOutside(reason)

    def check_readback(self) -> bool:
        """Read back now and say whether it agrees with the last command (after the re-reads)."""
        self._checked_command = None
        raw = self.read_actuators()
        return self.last_command is None or self._agrees(raw, self.last_command)

    def _agrees(self, raw: FloatArray, command: FloatArray) -> bool:
        return bool(np.all(np.abs(np.asarray(raw, dtype=np.float64) - command) <= self.policy.readback_tolerance))

    # Every acquisition of the objective (after a write, at reset, for confirmation, in dial-in).
    readings: int = 0
    _confirming_floor = False  # re-reads of the floor check must not start another floor check
    _last_confirmation: tuple[int, Confirmation] | None = None  # (writes then, verdict) of the last attempt

    def read_objective(self) -> ObjectiveReading:
        """A measurement of the commanded setting; pauses while the beam is off, aborts below the floor."""
        run = self.run_record
        deadline: float | None = None
        while True:
            try:
                reading = self.inner.read_objective()
                break
            except BeamUnavailable as exc:
                if run is None or run.state in ("aborted", "finished"):
                    raise
                if deadline is None:
                    deadline = time.monotonic() + self.policy.beam_wait_timeout_s
                self._wait_for_beam(run, str(exc) or "beam unavailable", deadline)
        self.readings += 1
        self.last_reading = reading
        if run is not None and run.state == "running":
            self._track(run, reading)
        return reading

    @property
    def success_rule(self) -> SuccessRule:
        return SuccessRule(self.policy.success)

    def confirm(self, first: ObjectiveReading, threshold: float) -> Confirmation:
        """Is the intensity at the present setting above `threshold` (raw units)? `first` crossed it;
        the success rule reads again here (no write) until its bound decides. The run remembers the
        best setting judged on such verdicts (dial-in goes back to it)."""
        run = self.run_record
        running = run is not None and run.state == "running"
        attempt = self.attempts + 1 if running else 1
        previous = self._last_confirmation
        same_setting = previous is not None and previous[0] == self.writes and running
        pool = previous[1].pool if previous is not None and same_setting else None
        verdict = self.success_rule.decide(first, threshold, self.read_objective, attempt=attempt, pool=pool)
        self._last_confirmation = (self.writes, verdict)  # nothing written since: the next attempt goes on
        if run is not None and running:
            run.confirmations += 1
            self.attempts += 1
            self._remember_confirmed(run, verdict.estimate)
        return verdict

    def restart_confirmations(self) -> None:
        """A new correction (an env episode) spends the success rule's error afresh: the guarantee
        against a false success is per correction. A training run's later episodes would otherwise
        inherit hundreds of attempts, and with them a bound no reading can clear."""
        self.attempts = 0

    # -- runs: start setting, best setting, pauses and aborts -----------------------------
    def begin_run(self) -> RunRecord:
        """Save the present setting as the one to return to; reset the best seen. A start outside
        the limits is recorded (and refused when `outside_limits` is "refuse")."""
        start = self.current_command()
        outside = bool(np.any(start < self.lower) or np.any(start > self.upper))
        if outside and self.policy.outside_limits == "refuse":
            raise LimitViolation(
                f"the machine is at {start.tolist()}, outside its limits {self.lower.tolist()} - "
                f"{self.upper.tolist()}; refusing to start (outside_limits = 'refuse')"
            )
        self.run_record = RunRecord(start_setting=start, start_outside_limits=outside)
        self.attempts = 0
        return self.run_record

    def end_run(self) -> None:
        if self.run_record is not None and self.run_record.state != "aborted":
            self._set_state(self.run_record, "finished", None)

    @contextlib.contextmanager
    def run(self) -> Iterator[RunRecord]:
        """`with machine.run():` — any exception or cancel inside applies `on_abort`, then propagates.

        A start outside the limits is first ramped into them. After a refused write or a move
        from outside, the run holds: it has no right (or no basis) to move the machine again."""
        record = self.begin_run()
        try:
            if record.start_outside_limits:
                self.move_to(np.clip(record.start_setting, self.lower, self.upper))
            yield record
        except BaseException as exc:
            if record.state != "aborted":
                reason = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                self.abort(reason, on_abort="hold" if isinstance(exc, HANDS_OFF) else None)
            raise
        else:
            self.end_run()

    def abort(self, reason: str, on_abort: OnAbort | None = None) -> RunRecord | None:
        """Apply `on_abort` (restore the start, go to the best, or hold) and mark the run aborted.

        A failing restore (the control system is gone) is recorded in `restore_error`, not
        raised: the caller is already handling the first failure. Calling `abort()` again
        on such a run retries the restore.
        """
        run = self.run_record
        if run is None or run.state == "finished":
            return run
        if run.state == "aborted":
            if run.restore_error is None or run.aborted_with is None:
                return run
            action: OnAbort = run.aborted_with
            run.restore_error = None  # the restore failed before: try it again (the server may be back)
        else:
            action = on_abort or self.policy.on_abort
            self._set_state(run, "aborted", reason)
            run.aborted_with = action
        goal = None
        if action == "restore_start":
            goal = run.start_setting
        elif action == "go_to_best":
            goal = run.best_setting if run.best_setting is not None else run.start_setting
        if goal is not None:
            self._restoring = True
            try:
                self.move_to(goal)  # clipped to the limits: a start outside them is not restored outside
                run.restored_to = self.current_command()
            except Exception as exc:  # the restore may meet the same dead server (or be fenced out)
                run.restore_error = f"{type(exc).__name__}: {exc}"
            finally:
                self._restoring = False
        return run

    def leave_as_found(self, moved_by: str | None = None) -> RunRecord | None:
        """End of a verification or a training that ran to its end: back to the setting it started from
        (or its best confirmed one, `on_end`), ramped, guarded and audited like any write. Nothing moves when
        the run was lent to another (the machine is that run's result now), when the caller knows of another
        writer since the run began (`moved_by`, e.g. from the audit log), or when `on_end` is "stay"."""
        run = self.run_record
        if run is None or run.state != "running":
            return run
        if run.lent or moved_by:
            run.left_with = f"stay: {'another run had the machine during this one' if run.lent else moved_by}"
            return run
        action = self.policy.on_end
        if action == "stay":
            run.left_with = "stay"
            return run
        goal = run.start_setting
        if action == "go_to_best":
            goal = next((s for s in (run.best_confirmed_setting, run.best_setting) if s is not None), run.start_setting)
        self.move_to(goal)  # clipped to the limits: a start outside them is not restored outside
        run.restored_to, run.left_with = self.current_command(), action
        return run

    def dial_in(
        self, final: ObjectiveReading | Confirmation | None = None, tolerance: float | None = None,
        threshold: float | None = None,
    ) -> DialInReport:
        """End of a correction: stay on a confirmed final setting; otherwise, if the final intensity
        (`final`, else measured now) is below the best setting judged on confirmed readings (else
        the best single reading) by more than `tolerance`, go there; measure once more and, with a
        `threshold` (raw units), let the success rule judge the setting left on the machine."""
        run = self.run_record
        tolerance = self.policy.dial_in_tolerance if tolerance is None else tolerance
        if isinstance(final, Confirmation) and final.confirmed:
            best = final.estimate if run is None or run.best_confirmed_intensity is None \
                else max(final.estimate, run.best_confirmed_intensity)
            return DialInReport(False, float(final.estimate), float(best), self.current_command().tolist(),
                                final, final.true_value)
        if final is None:
            final = self.read_objective()
        final_value = float(final.estimate if isinstance(final, Confirmation) else final.value)
        best, best_setting = final_value, None
        # Exact readings (or the rule off: success judged on single readings): the best single reading is the
        # best setting. Noisy ones: the best judged on confirmed readings, the best single one only if
        # nothing was ever confirmed.
        single = self.policy.success.mode == "off" or self.policy.success.noise == 0
        if (run is not None and not single and run.best_confirmed_setting is not None
                and run.best_confirmed_intensity is not None):
            best, best_setting = float(run.best_confirmed_intensity), run.best_confirmed_setting
        elif run is not None and run.best_setting is not None:
            best, best_setting = float(run.best_intensity), run.best_setting
        moved = False
        if best_setting is not None and final_value < best - tolerance:
            self.move_to(best_setting)
            moved = True
        elif isinstance(final, Confirmation):  # judged here already: its readings are the measurement
            return DialInReport(False, final_value, max(best, final_value), self.current_command().tolist(),
                                final, final.true_value)
        remeasured = self.read_objective()
        verdict = None
        if threshold is not None and remeasured.value > threshold:
            verdict = self.confirm(remeasured, threshold)
        value = verdict.estimate if verdict is not None else remeasured.value
        true = verdict.true_value if verdict is not None else remeasured.true_value
        return DialInReport(moved, float(value), max(best, final_value), self.current_command().tolist(), verdict, true)

    def _remember_confirmed(self, run: RunRecord, value: float) -> None:
        if run.best_confirmed_intensity is None or value > run.best_confirmed_intensity:
            run.best_confirmed_intensity, run.best_confirmed_setting = float(value), self.current_command()

    def _track(self, run: RunRecord, reading: ObjectiveReading) -> None:
        value = float(reading.value)
        if run.start_intensity is None:
            run.start_intensity = value
        if value > run.best_intensity:
            run.best_intensity, run.best_setting = value, self.current_command()
        rule = self.success_rule
        if rule.exact(reading) and not rule.off:
            self._remember_confirmed(run, value)  # an exact reading is as good as a confirmed one
        floor = self.policy.floor
        if floor is None or self._confirming_floor or not (run.start_intensity > 0):
            return
        limit = floor * run.start_intensity
        if value >= limit:
            return
        # One noisy reading is no reason to abort: the success rule, turned around, must agree.
        self._confirming_floor = True
        try:
            verdict = rule.decide(reading, limit, self.read_objective, direction="below")
        finally:
            self._confirming_floor = False
        if verdict.confirmed:
            readings = f" ({verdict.readings} readings)" if verdict.readings > 1 else ""
            reason = (f"intensity {verdict.estimate:.4g} fell below the floor {floor:g} x start "
                      f"{run.start_intensity:.4g}{readings}")
            self.abort(reason)
            raise RunAborted(reason)

    def _wait_for_beam(self, run: RunRecord, reason: str, deadline: float) -> None:
        """Pause until the beam is back (then settle), or abort once `deadline` has passed."""
        if run.state != "paused":
            run.pauses += 1
            self.pauses += 1
            self._set_state(run, "paused", reason)
        while True:
            try:
                available = self.inner.beam_available()
            except BeamUnavailable:
                available = False  # other errors (a dead server) are not a beam pause: they propagate
            if available:
                break
            if time.monotonic() >= deadline:
                message = f"{reason}: no beam for {self.policy.beam_wait_timeout_s:g} s"
                self.abort(message)
                raise RunAborted(message)
            if self.policy.beam_poll_s:
                time.sleep(self.policy.beam_poll_s)
        if self.policy.beam_settle_s:
            time.sleep(self.policy.beam_settle_s)
        self._set_state(run, "running", None)

    def _set_state(self, run: RunRecord, state: str, reason: str | None) -> None:
        run.state, run.reason = state, reason
        for listener in self.state_listeners:
            listener(state, reason)

    def report(self) -> dict[str, Any]:
        """Counters for a job's result: writes, clipped requests, pauses, stale read-backs, the run."""
        return {
            "writes": self.writes,
            "readings": self.readings,
            "success_rule": self.policy.success.summary(),
            "clipped_writes": self.clipped_writes,
            "pauses": self.pauses,
            "readback": self.readback.to_dict(),
            "run": None if self.run_record is None else self.run_record.to_dict(),
        }

    def beam_available(self) -> bool:
        return self.inner.beam_available()

    def close(self) -> None:
        self.inner.close()


def run_window(machine: SafeMachine, mode: WindowMode, reference: Sequence[float], half_range: float) -> Window:
    """The normalised window of a run: around the configured reference or the present setting."""
    if mode == "reference":
        return Window(reference, half_range)
    if mode == "current":
        return Window(machine.current_command().tolist(), half_range)
    raise ValueError(f"unknown window mode '{mode}'; use 'reference' or 'current'")
