"""Typed machine errors: callers (env, safety layer, jobs) react to the kind, not to a message."""

from __future__ import annotations


class MachineError(RuntimeError):
    """Base class of every error raised by a machine backend."""


class BeamUnavailable(MachineError):
    """The beam (or another interlock) is off: readings would be meaningless."""


class ReadTimeout(MachineError):
    """A read of an actuator or of the objective did not answer in time."""


class WriteRejected(MachineError):
    """The control system refused a set-point."""


class LimitViolation(MachineError):
    """A requested set-point lies outside the machine's hard limits."""


class ConfigError(ValueError):
    """A machines file or a machine entry is invalid; the message names the problem."""
