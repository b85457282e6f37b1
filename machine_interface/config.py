"""The machine registry: machines are named and configured in a file, not in code.

A machines file (TOML) holds `[[machines]]` tables; each has a `name` and a `backend`.
Without a file, the built-in default is the simulated FERMI as `fermi-sim`.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from machine_interface.env import MachineEnv
from machine_interface.errors import ConfigError
from machine_interface.fermi_sim import HALF_RANGE, MAX_STEP, RAW_MAX, RAW_MIN, REFERENCE, FermiSim, FermiSimOptions
from machine_interface.fermi_twin import FermiTwin, FermiTwinOptions
from machine_interface.protocol import Machine
from machine_interface.safety import (
    OnAbort,
    OutsideLimits,
    SafeMachine,
    SafetyPolicy,
    Window,
    WindowMode,
    run_window,
)
from machine_interface.shared import SharedMachine, Snapshottable, StateStore
from machine_interface.success import SuccessConfig

MACHINES_ENV_VAR = "BEAMTUNE_MACHINES"
DEFAULT_MACHINE = "fermi-sim"
TWIN_MACHINE = "fermi-2020-twin"


class MachineConfigBase(BaseModel):
    """Keys every backend shares: the window, the limits, the episode and the safety layer."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)

    name: str = Field(min_length=1, max_length=128, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")  # runs.machine
    backend: str
    reference: list[float] = Field(default_factory=lambda: REFERENCE.tolist())
    half_range: float = Field(HALF_RANGE, gt=0)
    max_step: float = Field(MAX_STEP, gt=0)
    limits: list[tuple[float, float]] = Field(default_factory=lambda: [(RAW_MIN, RAW_MAX)] * 4)
    settle_s: float = Field(0.0, ge=0)
    max_episode_steps: int = Field(10, ge=1)
    threshold: float = Field(0.95, gt=0)
    reference_intensity: float = Field(1.0, gt=0)
    # The safety layer (machine_interface.safety.SafetyPolicy), in the machines file as `window = ...`.
    window_mode: WindowMode = Field(
        "reference", alias="window", description="centre on 'reference' or on the setting at the run's start"
    )
    on_abort: OnAbort = "restore_start"
    floor: float | None = Field(None, ge=0, lt=1)
    beam_wait_timeout_s: float = Field(600.0, ge=0)
    beam_poll_s: float = Field(1.0, ge=0)
    beam_settle_s: float = Field(0.0, ge=0)
    readback_tolerance: float = Field(2.0, ge=0)
    readback_retries: int = Field(3, ge=0)
    readback_wait_s: float = Field(0.25, ge=0)
    dial_in_tolerance: float = Field(0.05, ge=0)
    outside_limits: OutsideLimits = "ramp_in"
    moved_tolerance: float = Field(0.1, gt=0, le=1)
    # `[machines.success]`: how a success is confirmed (machine_interface.success); on by default.
    success: SuccessConfig = Field(default_factory=SuccessConfig)

    @model_validator(mode="after")
    def _consistent(self) -> MachineConfigBase:
        if len(self.limits) != len(self.reference):
            raise ValueError(f"{len(self.limits)} limit pairs for {len(self.reference)} reference values")
        for i, (lo, hi) in enumerate(self.limits):
            if lo >= hi:
                raise ValueError(f"limits[{i}]: lower {lo} is not below upper {hi}")
            if not lo <= self.reference[i] <= hi:
                raise ValueError(f"reference[{i}] = {self.reference[i]} lies outside limits [{lo}, {hi}]")
        return self

    def window(self) -> Window:
        return Window(self.reference, self.half_range)

    def safety_policy(self) -> SafetyPolicy:
        return SafetyPolicy(
            on_abort=self.on_abort,
            floor=self.floor,
            beam_wait_timeout_s=self.beam_wait_timeout_s,
            beam_poll_s=self.beam_poll_s,
            beam_settle_s=self.beam_settle_s,
            readback_tolerance=self.readback_tolerance,
            readback_retries=self.readback_retries,
            readback_wait_s=self.readback_wait_s,
            dial_in_tolerance=self.dial_in_tolerance,
            outside_limits=self.outside_limits,
            moved_tolerance=self.moved_tolerance,
            success=self.success_config(),
        )

    def success_config(self) -> SuccessConfig:
        """The success rule as configured; simulators fill in what they know about their own noise."""
        return self.success

    def _noise_free(self, noise_free: bool) -> SuccessConfig:
        """A simulator without noise returns exact readings: one reading decides (unless configured)."""
        if noise_free and self.success.noise is None:
            return self.success.model_copy(update={"noise": 0.0})
        return self.success


class FermiSimConfig(MachineConfigBase):
    """The simulated FERMI; `[machines.sim]` takes any `FermiSimOptions` field."""

    backend: Literal["fermi_sim"] = "fermi_sim"
    sim: FermiSimOptions = Field(default_factory=FermiSimOptions)
    # A simulated read-back stays stale until the next write and a simulated beam returns
    # after polls, not seconds: re-reading or waiting would only cost time (and random draws).
    readback_retries: int = Field(0, ge=0)
    readback_wait_s: float = Field(0.0, ge=0)
    beam_poll_s: float = Field(0.0, ge=0)

    def success_config(self) -> SuccessConfig:
        return self._noise_free(self.sim.noise == 0)


class ControlSystemConfig(MachineConfigBase):
    """What the TANGO and EPICS entries share: one actuator per axis, and the beam's settle time."""

    actuators: Sequence[Any]
    beam: Any = None
    reconnect_attempts: int = Field(3, ge=0, description="reconnections tried when the server or IOC has gone away")
    reconnect_wait_s: float = Field(1.0, ge=0)

    @model_validator(mode="after")
    def _one_actuator_per_axis(self) -> ControlSystemConfig:
        if len(self.actuators) != len(self.reference):
            raise ValueError(f"{len(self.actuators)} actuators for {len(self.reference)} reference values")
        return self

    def safety_policy(self) -> SafetyPolicy:
        policy = super().safety_policy()
        if self.beam is not None:
            settle = max(policy.beam_settle_s, self.beam.wait_after_return_s)
            policy = policy.model_copy(update={"beam_settle_s": settle})
        return policy


# -- TANGO (machine_interface.tango_backend) -------------------------------------------------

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




# -- EPICS Channel Access (machine_interface.epics_backend) --------------------------------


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



# -- the FERMI twin fitted to real data (machine_interface.fermi_twin) -----------------------


class FermiTwinConfig(MachineConfigBase):
    """The twin; `[machines.twin] params = "FILE.json"` points it at a fit of a lab's own data."""

    backend: Literal["fermi_twin"] = "fermi_twin"
    twin: FermiTwinOptions = Field(default_factory=FermiTwinOptions)
    # Like the simulator, a twin's stale read-back lasts until the next write: count, do not wait.
    readback_retries: int = Field(0, ge=0)
    readback_wait_s: float = Field(0.0, ge=0)
    beam_poll_s: float = Field(0.0, ge=0)

    def success_config(self) -> SuccessConfig:
        return self._noise_free(not self.twin.noise)


AnyMachineConfig = FermiSimConfig | TangoConfig | EpicsConfig | FermiTwinConfig
MachineConfig = Annotated[AnyMachineConfig, Field(discriminator="backend")]


class MachinesFile(BaseModel):
    model_config = ConfigDict(extra="forbid")

    machines: list[MachineConfig] = Field(min_length=1)

    @model_validator(mode="after")
    def _unique_names(self) -> MachinesFile:
        names = [m.name for m in self.machines]
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"machine names must be unique, repeated: {', '.join(duplicates)}")
        return self


def default_machines() -> dict[str, AnyMachineConfig]:
    return {DEFAULT_MACHINE: FermiSimConfig(name=DEFAULT_MACHINE), TWIN_MACHINE: FermiTwinConfig(name=TWIN_MACHINE)}


def _format_validation_error(path: Path, error: ValidationError) -> str:
    first = error.errors()[0]
    where = ".".join(str(part) for part in first["loc"])
    more = f" (and {error.error_count() - 1} more)" if error.error_count() > 1 else ""
    return f"{path}: {where}: {first['msg']}{more}"


def load_machines(path: str | Path | None = None) -> dict[str, AnyMachineConfig]:
    """Read the machines file (argument, then $BEAMTUNE_MACHINES, then the built-in default)."""
    if path is None:
        path = os.environ.get(MACHINES_ENV_VAR) or None
    if path is None:
        return default_machines()
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ConfigError(f"machines file not found: {path}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML: {exc}") from None
    try:
        parsed = MachinesFile.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_format_validation_error(path, exc)) from None
    return {m.name: m for m in parsed.machines}


def get_machine_config(name: str, path: str | Path | None = None) -> AnyMachineConfig:
    machines = load_machines(path)
    if name not in machines:
        raise ConfigError(f"unknown machine '{name}'; known: {', '.join(sorted(machines))}")
    return machines[name]


MachineFactory = Callable[[Any], Machine]


def _open_tango(config: TangoConfig) -> Machine:
    from machine_interface.tango_backend import TangoMachine  # needs PyTango only when used

    return TangoMachine(config)


def _open_epics(config: EpicsConfig) -> Machine:
    from machine_interface.epics_backend import EpicsMachine  # needs caproto only when used

    return EpicsMachine(config)


BACKENDS: dict[str, MachineFactory] = {
    "fermi_sim": lambda config: FermiSim(
        config.sim.model_copy(update={"settle_s": max(config.settle_s, config.sim.settle_s)})
    ),
    "tango": _open_tango,
    "epics": _open_epics,
    "fermi_twin": lambda config: FermiTwin(
        config.twin.model_copy(update={"settle_s": max(config.settle_s, config.twin.settle_s)})
    ),
}


def open_machine(config: MachineConfigBase, state_store: StateStore | None = None) -> SafeMachine:
    """Connect to the configured backend, behind the safety layer. With a `state_store`, a simulated
    backend keeps its state there, so every process that opens the machine sees the same one
    (machine_interface.shared); real adapters ignore it."""
    factory = BACKENDS.get(config.backend)
    if factory is None:
        raise ConfigError(f"machine '{config.name}': backend '{config.backend}' is not available")
    backend = factory(config)
    if state_store is not None and isinstance(backend, Snapshottable):
        backend = SharedMachine(config.name, backend, state_store)
    return SafeMachine(backend, limits=config.limits, max_step=config.max_step, policy=config.safety_policy())


def make_env(config: MachineConfigBase, *, max_episode_steps: int | None = None,
             state_store: StateStore | None = None) -> MachineEnv:
    machine = open_machine(config, state_store)
    return MachineEnv(
        machine,
        run_window(machine, config.window_mode, config.reference, config.half_range),
        max_episode_steps=max_episode_steps or config.max_episode_steps,
        threshold=config.threshold,
        reference_intensity=config.reference_intensity,
    )


def make_fermi_sim_env(max_episode_steps: int | None = None, **sim_options: Any) -> MachineEnv:
    """Entry point of `beamtune/FermiSeedLaser-v0`: keyword arguments are `FermiSimOptions`."""
    config = FermiSimConfig(name=DEFAULT_MACHINE, sim=FermiSimOptions(**sim_options))
    env = make_env(config)
    env.max_episode_steps = max_episode_steps  # gymnasium's TimeLimit truncates when made by id
    return env


def make_fermi_twin_env(max_episode_steps: int | None = None, **twin_options: Any) -> MachineEnv:
    """Entry point of `beamtune/FermiSeedLaserTwin-v0`: keyword arguments are `FermiTwinOptions`."""
    config = FermiTwinConfig(name=TWIN_MACHINE, twin=FermiTwinOptions(**twin_options))
    env = make_env(config)
    env.max_episode_steps = max_episode_steps
    return env
