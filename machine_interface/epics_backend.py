"""The EPICS adapter (Channel Access through caproto's threading client).

Actuators are set-point PVs with optional read-back PVs; the objective is a scalar PV
or a waveform of shots (the median is used); an optional beam PV below a threshold
means the beam is unavailable. caproto re-searches a PV whose server went away, so a
restarted IOC is found again; a PV that does not answer within the timeout (after the
configured retries) raises a typed error naming it. A put that got no answer in time may
have been done: its retry sends the same absolute value again, which the IOC logs as a
second put of that value (harmless, and inside the same fenced, audited write).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from machine_interface.errors import BeamUnavailable, MachineError, ReadTimeout, WriteRejected
from machine_interface.machine_config import ControlSystemConfig
from machine_interface.protocol import ActuatorSpec, FloatArray, ObjectiveReading
from machine_interface.safety import check_hard_limits

T = TypeVar("T")


# -- the machines-file entry (backend = "epics") -----------------------------------------------------
class EpicsActuator(BaseModel):
    model_config = ConfigDict(extra="forbid")

    setpoint: str = Field(min_length=1)
    readback: str | None = Field(None, min_length=1, description="the set-point is read back if absent")


class EpicsObjective(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pv: str = Field(min_length=1, description="a scalar, or a waveform of shots (the median is used)")


class EpicsBeam(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pv: str = Field(min_length=1)
    threshold: float = Field(description="below it the beam is unavailable")
    wait_after_return_s: float = Field(0.0, ge=0, description="settle time once the beam is back")


class EpicsConfig(ControlSystemConfig):
    backend: Literal["epics"] = "epics"
    actuators: list[EpicsActuator] = Field(min_length=1)
    objective: EpicsObjective
    beam: EpicsBeam | None = None
    timeout_s: float = Field(2.0, gt=0, description="per read or write; a slower answer is a ReadTimeout")


class EpicsMachine:
    """Implements `machine_interface.protocol.Machine` over Channel Access."""

    def __init__(self, config: EpicsConfig) -> None:
        from caproto import CaprotoError
        from caproto.threading.client import Context

        self.config = config
        self._errors: tuple[type[BaseException], ...] = (CaprotoError, TimeoutError, OSError)
        self._context = Context(timeout=config.timeout_s)
        self._pvs: dict[str, Any] = {}
        self._actuators = tuple(
            ActuatorSpec(a.setpoint, float(lo), float(hi), float(config.max_step))
            for a, (lo, hi) in zip(config.actuators, config.limits, strict=True)
        )
        self.reconnects = 0
        names = [a.setpoint for a in config.actuators] + [a.readback for a in config.actuators if a.readback]
        names.append(config.objective.pv)
        if config.beam is not None:
            names.append(config.beam.pv)
        for pv in self._context.get_pvs(*names, timeout=config.timeout_s):  # search them all at once
            self._pvs[pv.name] = pv

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return self._actuators

    def _call(self, name: str, what: str, action: Callable[[Any], T], *, writing: bool = False) -> T:
        attempts = self.config.reconnect_attempts
        for attempt in range(attempts + 1):
            pv = self._pvs.get(name)
            if pv is None:
                (pv,) = self._context.get_pvs(name, timeout=self.config.timeout_s)
                self._pvs[name] = pv
            try:
                return action(pv)
            except self._errors as exc:
                if attempt == attempts:
                    kind = WriteRejected if writing and "ErrorResponse" in type(exc).__name__ else ReadTimeout
                    raise kind(
                        f"EPICS {name} {what}: no answer within {self.config.timeout_s:g} s "
                        f"after {attempts + 1} attempts ({type(exc).__name__}: {exc})"
                    ) from None
                self.reconnects += 1  # caproto keeps searching for it; give the IOC time to return
                time.sleep(self.config.reconnect_wait_s)
        raise AssertionError("unreachable")

    def _write(self, name: str, value: float) -> None:
        timeout = self.config.timeout_s
        self._call(name, "write", lambda pv: pv.write([value], wait=True, timeout=timeout), writing=True)

    def _read(self, name: str) -> np.ndarray[Any, np.dtype[np.float64]]:
        timeout = self.config.timeout_s
        data = self._call(name, "read", lambda pv: pv.read(timeout=timeout).data)
        values = np.asarray(data, dtype=np.float64).ravel()
        if values.size == 0:
            raise MachineError(f"EPICS {name}: read returned no value")
        return values

    def read_actuators(self) -> FloatArray:
        return np.array([self._read(a.readback or a.setpoint)[0] for a in self.config.actuators])

    def write_actuators(self, values: FloatArray) -> None:
        values = check_hard_limits(self._actuators, values, current=self.read_actuators)
        for actuator, value in zip(self.config.actuators, values, strict=True):
            self._write(actuator.setpoint, float(value))
        if self.config.settle_s:
            time.sleep(self.config.settle_s)

    def read_objective(self) -> ObjectiveReading:
        if not self.beam_available():
            beam = self.config.beam
            assert beam is not None
            raise BeamUnavailable(f"EPICS {beam.pv} below {beam.threshold:g}")
        values = self._read(self.config.objective.pv)
        if values.size == 1:
            return ObjectiveReading(value=float(values[0]))
        return ObjectiveReading(value=float(np.median(values)), shots=tuple(float(x) for x in values))

    def beam_available(self) -> bool:
        beam = self.config.beam
        return beam is None or float(self._read(beam.pv)[0]) >= beam.threshold

    def close(self) -> None:
        self._context.disconnect()
