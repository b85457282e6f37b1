"""The TANGO adapter (PyTango): FERMI's control system, configured in the machines file.

Actuators are device attributes (written as set-points, read back as values); the
objective is a command returning the last N shots (the median is used) or a scalar
attribute; an optional security device's attribute (the bunch charge) below a threshold
means the beam is unavailable. Every call has a timeout; a call that fails because the
server went away is retried on a fresh proxy (the server may have restarted) before a
typed error naming the device is raised.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

from machine_interface.errors import BeamUnavailable, MachineError, ReadTimeout, WriteRejected
from machine_interface.machine_config import ControlSystemConfig
from machine_interface.protocol import ActuatorSpec, FloatArray, ObjectiveReading
from machine_interface.safety import check_hard_limits

T = TypeVar("T")

# DevFailed reasons that mean "the server is not there (now)": worth a fresh proxy and a retry.
_CONNECTION_REASONS = ("TRANSIENT", "API_CantConnectToDevice", "API_DeviceNotExported", "API_ServerNotRunning",
                       "API_CorbaException", "API_DeviceNotDefined", "COMM_FAILURE", "OBJECT_NOT_EXIST")
_TIMEOUT_REASONS = ("API_DeviceTimedOut", "TIMEOUT")


def _reason(exc: BaseException) -> str:
    args = getattr(exc, "args", ())
    if args and hasattr(args[0], "reason"):
        return " / ".join(f"{err.reason}: {err.desc.strip()}" for err in args[:2])
    return str(exc)


# -- the machines-file entry (backend = "tango") -----------------------------------------------------
class TangoActuator(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str = Field(min_length=1, description="any name PyTango accepts, incl. tango://host:port/a/b/c#dbase=no")
    attribute: str = Field(min_length=1)


class TangoObjective(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str = Field(min_length=1)
    command: str | None = Field(None, min_length=1, description="returns the last `shots` shots; the median is used")
    shots: int = Field(25, ge=1)
    attribute: str | None = Field(None, min_length=1, description="a scalar attribute, instead of a command")

    @model_validator(mode="after")
    def _one_source(self) -> TangoObjective:
        if (self.command is None) == (self.attribute is None):
            raise ValueError("give exactly one of 'command' and 'attribute'")
        return self


class TangoBeam(BaseModel):
    model_config = ConfigDict(extra="forbid")

    device: str = Field(min_length=1)
    attribute: str = Field(min_length=1)
    threshold: float = Field(description="below it the beam is unavailable")
    wait_after_return_s: float = Field(60.0, ge=0, description="settle time once the beam is back")


class TangoConfig(ControlSystemConfig):
    backend: Literal["tango"] = "tango"
    actuators: list[TangoActuator] = Field(min_length=1)
    objective: TangoObjective
    beam: TangoBeam | None = None
    timeout_s: float = Field(3.0, gt=0, description="per call; a slower answer is a ReadTimeout")


class TangoMachine:
    """Implements `machine_interface.protocol.Machine` over PyTango device proxies."""

    def __init__(self, config: TangoConfig) -> None:
        import tango  # imported here so the rest of Beamtune works without PyTango

        self._tango = tango
        self.config = config
        self._proxies: dict[str, Any] = {}
        self._actuators = tuple(
            ActuatorSpec(f"{a.device}/{a.attribute}", float(lo), float(hi), float(config.max_step))
            for a, (lo, hi) in zip(config.actuators, config.limits, strict=True)
        )
        self.reconnects = 0

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return self._actuators

    # -- plumbing ----------------------------------------------------------------------------
    def _proxy(self, device: str) -> Any:
        proxy = self._proxies.get(device)
        if proxy is None:
            proxy = self._tango.DeviceProxy(device)
            proxy.set_timeout_millis(int(self.config.timeout_s * 1000))
            self._proxies[device] = proxy
        return proxy

    def _call(self, device: str, what: str, action: Callable[[Any], T], *, writing: bool = False) -> T:
        """Run `action(proxy)`; on a lost connection retry with a fresh proxy, then raise a typed error."""
        attempts = self.config.reconnect_attempts
        for attempt in range(attempts + 1):
            try:
                return action(self._proxy(device))
            except self._tango.DevFailed as exc:
                reason = _reason(exc)
                where = f"TANGO {device} {what}"
                if any(key in reason for key in _TIMEOUT_REASONS):
                    raise ReadTimeout(f"{where}: no answer within {self.config.timeout_s:g} s ({reason})") from None
                if not any(key in reason for key in _CONNECTION_REASONS):
                    if writing:
                        raise WriteRejected(f"{where}: refused ({reason})") from None
                    raise MachineError(f"{where}: {reason}") from None
                self._proxies.pop(device, None)  # the server may have restarted: reconnect
                if attempt == attempts:
                    raise ReadTimeout(
                        f"{where}: cannot connect after {attempts + 1} attempts ({reason})"
                    ) from None
                self.reconnects += 1
                time.sleep(self.config.reconnect_wait_s)
        raise AssertionError("unreachable")

    def _write(self, device: str, attribute: str, value: float) -> None:
        self._call(device, f"write {attribute}", lambda p: p.write_attribute(attribute, value), writing=True)

    def _read_attribute(self, device: str, attribute: str) -> Any:
        return self._call(device, f"read {attribute}", lambda p: p.read_attribute(attribute).value)

    # -- the Machine protocol ----------------------------------------------------------------
    def read_actuators(self) -> FloatArray:
        return np.array([float(self._read_attribute(a.device, a.attribute)) for a in self.config.actuators])

    def write_actuators(self, values: FloatArray) -> None:
        values = check_hard_limits(self._actuators, values, current=self.read_actuators)
        for actuator, value in zip(self.config.actuators, values, strict=True):
            self._write(actuator.device, actuator.attribute, float(value))
        if self.config.settle_s:
            time.sleep(self.config.settle_s)

    def read_objective(self) -> ObjectiveReading:
        if not self.beam_available():
            beam = self.config.beam
            assert beam is not None
            raise BeamUnavailable(f"TANGO {beam.device}/{beam.attribute} below {beam.threshold:g}")
        objective = self.config.objective
        if objective.command is not None:
            command, shots = objective.command, objective.shots
            data = self._call(objective.device, f"command {command}", lambda p: p.command_inout(command, shots))
            values = tuple(float(x) for x in np.asarray(data, dtype=np.float64).ravel())
            if not values:
                raise MachineError(f"TANGO {objective.device} {command} returned no shots")
            return ObjectiveReading(value=float(np.median(values)), shots=values)
        assert objective.attribute is not None
        return ObjectiveReading(value=float(self._read_attribute(objective.device, objective.attribute)))

    def beam_available(self) -> bool:
        beam = self.config.beam
        if beam is None:
            return True
        return float(self._read_attribute(beam.device, beam.attribute)) >= beam.threshold

    def close(self) -> None:
        self._proxies.clear()
