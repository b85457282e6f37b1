"""What every machine entry of the machines file shares (machine_interface.config reads the file).

Kept apart from the registry so that the TANGO and EPICS adapters can define their own entries
beside their code (tango_backend.TangoConfig, epics_backend.EpicsConfig) without an import circle:
this module imports no backend; the registry imports them all.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, ClassVar

from pydantic import BaseModel, ConfigDict, Field, model_validator

from machine_interface.fermi_sim import HALF_RANGE, MAX_STEP, RAW_MAX, RAW_MIN, REFERENCE
from machine_interface.safety import SafetyPolicy, Window, WindowMode
from machine_interface.success import SuccessConfig


class MachineConfigBase(BaseModel):
    """Keys every backend shares: the window, the limits, the episode, the safety layer and the success rule.

    The safety layer's settings are one table, `[machines.safety]` (a `SafetyPolicy`); keys of it given
    at the top of a machine's entry (a flat form machines files may use) are moved into it. A backend's own defaults for
    them (`SAFETY_DEFAULTS`, e.g. a simulator's stale read-back that no re-read can fix) apply where the
    file is silent."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True)
    SAFETY_DEFAULTS: ClassVar[dict[str, Any]] = {}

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
    # in the machines file as `window = ...`
    window_mode: WindowMode = Field(
        "reference", alias="window", description="centre on 'reference' or on the setting at the run's start"
    )
    # `[machines.safety]`: machine_interface.safety.SafetyPolicy, declared there once
    safety: SafetyPolicy = Field(default_factory=SafetyPolicy)
    # `[machines.success]`: how a success is confirmed (machine_interface.success); on by default.
    success: SuccessConfig = Field(default_factory=SuccessConfig)

    @model_validator(mode="before")
    @classmethod
    def _one_safety_table(cls, data: Any) -> Any:
        """Top-level safety keys go into `safety`, over the backend's defaults; each key is given once."""
        if not isinstance(data, dict):
            return data
        data = dict(data)
        given = data.get("safety", {})
        if isinstance(given, SafetyPolicy):
            given = given.model_dump(exclude_unset=True)
        if not isinstance(given, dict):
            return data
        given = dict(given)
        if "success" in given:
            raise ValueError("give the success rule as [machines.success], not inside [machines.safety]")
        for key in [k for k in data if k in SafetyPolicy.model_fields and k not in ("success",)]:
            if key in given:
                raise ValueError(f"'{key}' is given twice: at the top and in [machines.safety]")
            given[key] = data.pop(key)
        data["safety"] = {**cls.SAFETY_DEFAULTS, **given}
        return data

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
        """The safety layer's policy: the `safety` table with the machine's success rule."""
        return self.safety.model_copy(update={"success": self.success_config()})

    def success_config(self) -> SuccessConfig:
        """The success rule as configured; simulators fill in what they know about their own noise."""
        return self.success

    def _noise_free(self, noise_free: bool) -> SuccessConfig:
        """A simulator without noise returns exact readings: one reading decides (unless configured)."""
        if noise_free and self.success.noise is None:
            return self.success.model_copy(update={"noise": 0.0})
        return self.success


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
