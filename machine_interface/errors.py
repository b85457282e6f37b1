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


class FencedOut(MachineError):
    """This run no longer holds the machine (its lease lapsed and another run claimed it, or the
    holder cannot be checked): the write was refused, and nothing more may be written."""


class MovedFromOutside(MachineError):
    """A read-back jumped where neither the command nor a lagging read-back explains it: someone
    else moved the knobs. The run stops before its next write and restores nothing."""
