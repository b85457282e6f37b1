"""The machine registry: machines are named and configured in a file, not in code.

A machines file (TOML) holds `[[machines]]` tables; each has a `name` and a `backend`.
Without a file, the built-in default is the simulated FERMI as `fermi-sim`.
"""

from __future__ import annotations

import os
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from machine_interface.env import MachineEnv
from machine_interface.errors import ConfigError
from machine_interface.fermi_sim import HALF_RANGE, MAX_STEP, RAW_MAX, RAW_MIN, REFERENCE, FermiSim, FermiSimOptions
from machine_interface.protocol import Machine
from machine_interface.safety import SafeMachine, Window

MACHINES_ENV_VAR = "BEAMTUNE_MACHINES"
DEFAULT_MACHINE = "fermi-sim"


class MachineConfigBase(BaseModel):
    """Keys every backend shares: the window, the limits and the episode definition."""

    model_config = ConfigDict(extra="forbid")

    name: str = Field(min_length=1, pattern=r"^[A-Za-z0-9][A-Za-z0-9_.-]*$")
    backend: str
    reference: list[float] = Field(default_factory=lambda: REFERENCE.tolist())
    half_range: float = Field(HALF_RANGE, gt=0)
    max_step: float = Field(MAX_STEP, gt=0)
    limits: list[tuple[float, float]] = Field(default_factory=lambda: [(RAW_MIN, RAW_MAX)] * 4)
    settle_s: float = Field(0.0, ge=0)
    max_episode_steps: int = Field(10, ge=1)
    threshold: float = Field(0.95, gt=0)
    reference_intensity: float = Field(1.0, gt=0)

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


class FermiSimConfig(MachineConfigBase):
    """The simulated FERMI; `[machines.sim]` takes any `FermiSimOptions` field."""

    backend: Literal["fermi_sim"] = "fermi_sim"
    sim: FermiSimOptions = Field(default_factory=FermiSimOptions)


MachineConfig = Annotated[FermiSimConfig, Field(discriminator="backend")]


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


def default_machines() -> dict[str, FermiSimConfig]:
    return {DEFAULT_MACHINE: FermiSimConfig(name=DEFAULT_MACHINE)}


def _format_validation_error(path: Path, error: ValidationError) -> str:
    first = error.errors()[0]
    where = ".".join(str(part) for part in first["loc"])
    more = f" (and {error.error_count() - 1} more)" if error.error_count() > 1 else ""
    return f"{path}: {where}: {first['msg']}{more}"


def load_machines(path: str | Path | None = None) -> dict[str, FermiSimConfig]:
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


def get_machine_config(name: str, path: str | Path | None = None) -> FermiSimConfig:
    machines = load_machines(path)
    if name not in machines:
        raise ConfigError(f"unknown machine '{name}'; known: {', '.join(sorted(machines))}")
    return machines[name]


MachineFactory = Callable[[Any], Machine]
BACKENDS: dict[str, MachineFactory] = {
    "fermi_sim": lambda config: FermiSim(
        config.sim.model_copy(update={"settle_s": max(config.settle_s, config.sim.settle_s)})
    ),
}


def open_machine(config: MachineConfigBase) -> SafeMachine:
    """Connect to the configured backend, behind the safety layer."""
    factory = BACKENDS.get(config.backend)
    if factory is None:
        raise ConfigError(f"machine '{config.name}': backend '{config.backend}' is not available")
    return SafeMachine(factory(config), limits=config.limits, max_step=config.max_step)


def make_env(config: MachineConfigBase, *, max_episode_steps: int | None = None) -> MachineEnv:
    return MachineEnv(
        open_machine(config),
        config.window(),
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
