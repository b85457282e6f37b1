"""Everything that touches a machine: the protocol, backends, safety layer and gymnasium env."""

from gymnasium.envs.registration import register, registry

from machine_interface.env import MachineEnv
from machine_interface.errors import (
    BeamUnavailable,
    ConfigError,
    LimitViolation,
    MachineError,
    ReadTimeout,
    WriteRejected,
)
from machine_interface.fermi_sim import FermiSim, FermiSimOptions
from machine_interface.protocol import ActuatorSpec, Machine, ObjectiveReading
from machine_interface.safety import RunAborted, SafeMachine, SafetyPolicy, Window

FERMI_ENV_ID = "beamtune/FermiSeedLaser-v0"
FERMI_TWIN_ENV_ID = "beamtune/FermiSeedLaserTwin-v0"

if FERMI_ENV_ID not in registry:
    register(id=FERMI_ENV_ID, entry_point="machine_interface.config:make_fermi_sim_env", max_episode_steps=10)

if FERMI_TWIN_ENV_ID not in registry:
    register(id=FERMI_TWIN_ENV_ID, entry_point="machine_interface.config:make_fermi_twin_env", max_episode_steps=10)

__all__ = [
    "FERMI_ENV_ID",
    "FERMI_TWIN_ENV_ID",
    "ActuatorSpec",
    "BeamUnavailable",
    "ConfigError",
    "FermiSim",
    "FermiSimOptions",
    "LimitViolation",
    "Machine",
    "MachineEnv",
    "MachineError",
    "ObjectiveReading",
    "ReadTimeout",
    "RunAborted",
    "SafeMachine",
    "SafetyPolicy",
    "Window",
    "WriteRejected",
]
