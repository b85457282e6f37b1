"""The one place that decides what may be written to a machine.

Every consumer (the gymnasium env, the classical optimisers, the service) reaches a
machine only through `SafeMachine`: set-points are clipped to the hard raw limits and
to the maximal step per write, and large moves are ramped in steps of at most that size.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from machine_interface.errors import LimitViolation
from machine_interface.protocol import ActuatorSpec, FloatArray, Machine, ObjectiveReading

WriteListener = Callable[[FloatArray, FloatArray], None]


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
    ) -> None:
        self.inner = machine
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
        self.clipped_writes = 0  # requests that asked for more than the limits allow

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return tuple(
            ActuatorSpec(spec.name, float(lo), float(hi), float(step))
            for spec, lo, hi, step in zip(self.inner.actuators, self.lower, self.upper, self.max_step, strict=True)
        )

    def reseed(self, seed: int | None) -> None:
        """Forward a seed to simulated backends; real machines ignore it."""
        reseed = getattr(self.inner, "reseed", None)
        if callable(reseed):
            reseed(seed)
            self.last_command = None

    def safe_target(self, values: FloatArray) -> FloatArray:
        """The set-point a write of `values` would really send (clipped to limits and step)."""
        values = np.asarray(values, dtype=np.float64)
        if values.shape != self.lower.shape:
            raise LimitViolation(f"expected {self.lower.size} set-points, got shape {values.shape}")
        if not np.all(np.isfinite(values)):
            raise LimitViolation(f"set-points must be finite numbers, got {values.tolist()}")
        current = self.current_command()
        step = np.clip(values - current, -self.max_step, self.max_step)
        return np.clip(current + step, self.lower, self.upper)

    def write_actuators(self, values: FloatArray) -> None:
        target = self.safe_target(values)
        if not np.allclose(target, values):
            self.clipped_writes += 1
        old = self.current_command()
        self.inner.write_actuators(target)
        self.last_command = target
        self.writes += 1
        for listener in self.listeners:
            listener(old, target)

    def move_to(self, values: FloatArray) -> int:
        """Ramp to `values` (clipped to the limits) in writes of at most `max_step`; returns the count."""
        goal = np.clip(np.asarray(values, dtype=np.float64), self.lower, self.upper)
        if not np.all(np.isfinite(goal)):
            raise LimitViolation(f"set-points must be finite numbers, got {np.asarray(values).tolist()}")
        distance = np.abs(goal - self.current_command())
        count = int(np.max(np.ceil(distance / self.max_step - 1e-9))) if distance.size else 0
        start = self.current_command()
        for k in range(1, count + 1):
            self.write_actuators(start + (goal - start) * k / count)
        return count

    def current_command(self) -> FloatArray:
        """The last set-point sent, or the read-back if nothing was sent yet."""
        if self.last_command is None:
            self.last_command = np.clip(self.inner.read_actuators(), self.lower, self.upper)
        return self.last_command.copy()

    def read_actuators(self) -> FloatArray:
        return self.inner.read_actuators()

    def read_objective(self) -> ObjectiveReading:
        return self.inner.read_objective()

    def beam_available(self) -> bool:
        return self.inner.beam_available()

    def close(self) -> None:
        self.inner.close()
