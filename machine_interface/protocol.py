"""The `Machine` protocol: the only surface through which Beamtune touches hardware."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]


@dataclass(frozen=True)
class ActuatorSpec:
    """One actuator in raw control-system units."""

    name: str
    lower: float
    upper: float
    max_step: float


@dataclass(frozen=True)
class ObjectiveReading:
    """A measurement of the objective (for FERMI: FEL intensity I0 / I_ref).

    `shots` holds the raw shots the value was made from, if the machine gives them.
    `true_value` is only known to simulators; it lets benchmarks judge success on the
    noise-free intensity while the agent only ever sees `value`.
    """

    value: float
    shots: tuple[float, ...] = field(default=())
    true_value: float | None = None


@runtime_checkable
class Machine(Protocol):
    """What every backend (simulator, TANGO, EPICS) provides."""

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]: ...

    def read_actuators(self) -> FloatArray:
        """Raw read-back of every actuator, in the order of `actuators`."""
        ...

    def write_actuators(self, values: FloatArray) -> None:
        """Send raw set-points for every actuator (blocking until settled)."""
        ...

    def read_objective(self) -> ObjectiveReading: ...

    def beam_available(self) -> bool: ...

    def close(self) -> None: ...
