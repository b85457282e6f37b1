"""The machine registry: machines are named and configured in a file, not in code.

A machines file (TOML) holds `[[machines]]` tables; each has a `name` and a `backend`.
Without a file, the built-in default is the simulated FERMI as `fermi-sim`. The keys every
entry shares are in machine_interface.machine_config; the simulators' entries are here, the
TANGO and EPICS entries beside their adapters (tango_backend, epics_backend).
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from machine_interface.env import MachineEnv
from machine_interface.epics_backend import EpicsActuator, EpicsBeam, EpicsConfig, EpicsMachine, EpicsObjective
from machine_interface.errors import ConfigError
from machine_interface.fermi_sim import FermiSim, FermiSimOptions
from machine_interface.fermi_twin import FermiTwin, FermiTwinOptions
from machine_interface.machine_config import ControlSystemConfig, MachineConfigBase
from machine_interface.protocol import Machine
from machine_interface.safety import SafeMachine, run_window
from machine_interface.shared import SharedMachine, Snapshottable, StateStore
from machine_interface.success import SuccessConfig
from machine_interface.suggest import unknown_name
from machine_interface.tango_backend import TangoActuator, TangoBeam, TangoConfig, TangoMachine, TangoObjective

__all__ = [
    "DEFAULT_MACHINE", "MACHINES_ENV_VAR", "SIM_DAY_MACHINE", "TWIN_DAY_MACHINE", "TWIN_MACHINE", "TWIN_MONTH_MACHINE",
    "AnyMachineConfig", "ControlSystemConfig", "EpicsActuator",
    "EpicsBeam", "EpicsConfig", "EpicsObjective", "FermiSimConfig", "FermiTwinConfig", "MachineConfigBase",
    "MachinesFile", "TangoActuator", "TangoBeam", "TangoConfig", "TangoObjective", "default_machines",
    "get_machine_config", "load_machines", "make_env", "make_fermi_sim_env", "make_fermi_twin_env", "open_machine",
]

MACHINES_ENV_VAR = "BEAMTUNE_MACHINES"
DEFAULT_MACHINE = "fermi-sim"
TWIN_MACHINE = "fermi-2020-twin"
# The twin and the simulator with the landscape drifting on the simulated clock (machine_interface.drift).
TWIN_DAY_MACHINE = "fermi-twin-day"
TWIN_MONTH_MACHINE = "fermi-twin-month"
SIM_DAY_MACHINE = "fermi-sim-day"


class FermiSimConfig(MachineConfigBase):
    """The simulated FERMI; `[machines.sim]` takes any `FermiSimOptions` field."""

    backend: Literal["fermi_sim"] = "fermi_sim"
    sim: FermiSimOptions = Field(default_factory=FermiSimOptions)
    # A simulated read-back stays stale until the next write and a simulated beam returns
    # after polls, not seconds: re-reading or waiting would only cost time (and random draws).
    SAFETY_DEFAULTS: ClassVar[dict[str, Any]] = {"readback_retries": 0, "readback_wait_s": 0.0, "beam_poll_s": 0.0}

    def success_config(self) -> SuccessConfig:
        return self._noise_free(self.sim.noise == 0)


# -- the FERMI twin fitted to real data (machine_interface.fermi_twin) -----------------------


class FermiTwinConfig(MachineConfigBase):
    """The twin; `[machines.twin] params = "FILE.json"` points it at a fit of a lab's own data."""

    backend: Literal["fermi_twin"] = "fermi_twin"
    twin: FermiTwinOptions = Field(default_factory=FermiTwinOptions)
    # Like the simulator, a twin's stale read-back lasts until the next write: count, do not wait.
    SAFETY_DEFAULTS: ClassVar[dict[str, Any]] = {"readback_retries": 0, "readback_wait_s": 0.0, "beam_poll_s": 0.0}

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
    return {
        DEFAULT_MACHINE: FermiSimConfig(name=DEFAULT_MACHINE),
        TWIN_MACHINE: FermiTwinConfig(name=TWIN_MACHINE),
        TWIN_DAY_MACHINE: FermiTwinConfig(name=TWIN_DAY_MACHINE, twin=FermiTwinOptions(drift_regime="day")),
        TWIN_MONTH_MACHINE: FermiTwinConfig(name=TWIN_MONTH_MACHINE, twin=FermiTwinOptions(drift_regime="month")),
        SIM_DAY_MACHINE: FermiSimConfig(name=SIM_DAY_MACHINE, sim=FermiSimOptions(drift_regime="day")),
    }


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
        raise ConfigError(unknown_name("machine", name, machines))
    return machines[name]


MachineFactory = Callable[[Any], Machine]


BACKENDS: dict[str, MachineFactory] = {
    "fermi_sim": lambda config: FermiSim(
        config.sim.model_copy(update={"settle_s": max(config.settle_s, config.sim.settle_s)})
    ),
    "tango": TangoMachine,  # PyTango and caproto are imported when a machine is opened, not here
    "epics": EpicsMachine,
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
