"""Transitions as arrays, and the safe loader for FERMI-style pickled replay buffers.

A pickle from outside can run code when loaded naively, so the loader admits only the
handful of globals that numpy arrays need; anything else is rejected before it runs.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Sequence
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from machine_interface.protocol import FloatArray

FERMI_KEYS = ("obs1", "acts", "rews", "obs2", "done")

_ALLOWED_GLOBALS = {
    ("numpy", "ndarray"),
    ("numpy", "dtype"),
    ("numpy.core.multiarray", "_reconstruct"),
    ("numpy._core.multiarray", "_reconstruct"),
    ("numpy.core.multiarray", "scalar"),
    ("numpy._core.multiarray", "scalar"),
    ("collections", "OrderedDict"),
}


def commanded_setting(
    command: NDArray[Any], action: NDArray[Any], action_low: Any, action_high: Any, state_low: Any, state_high: Any
) -> NDArray[np.float64]:
    """Where a FERMI-style env sends the machine: the action, clipped to its limits, added to the
    last *command* (not the read-back, which may be stale), clipped to the state box."""
    sent = np.clip(np.asarray(action, dtype=np.float64), action_low, action_high)
    return np.clip(np.asarray(command, dtype=np.float64) + sent, state_low, state_high)


class UnsafePickleError(ValueError):
    """The pickle asks for something other than numpy arrays and plain containers."""


class InvalidBufferError(ValueError):
    """The file is not a replay buffer of the expected shape."""


class BufferTooLarge(InvalidBufferError):
    """The buffer would decode to more numbers than the caller allows (checked before decoding)."""


def decoded_size(value: Any) -> int:
    """How many numbers `np.asarray(value)` would hold, found without building it.

    A pickle can repeat references to one list: 11 KB of file became a (25, 1000, 1000) array. Nested
    lists and tuples are followed through their first element, which gives a rectangular array's shape
    (a ragged one numpy refuses before allocating anything); arrays report their own size.
    """
    size = 1
    while True:
        if isinstance(value, np.ndarray):
            if value.dtype != object or value.size == 0:
                return size * int(value.size)
            size, value = size * int(value.size), value.flat[0]
        elif isinstance(value, (list, tuple)):
            if not value:
                return 0
            size, value = size * len(value), value[0]
        else:
            return size


def check_decoded_size(arrays: dict[str, Any], max_values: int | None) -> None:
    """Refuse, before decoding, a buffer whose arrays would hold more than `max_values` numbers in all."""
    if max_values is None:
        return
    total = sum(decoded_size(value) for value in arrays.values())
    if total > max_values:
        raise BufferTooLarge(f"the buffer would decode to {total:,} numbers, more than the {max_values:,} allowed")


class _RestrictedUnpickler(pickle.Unpickler):
    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _ALLOWED_GLOBALS:
            return super().find_class(module, name)
        raise UnsafePickleError(f"refusing to load {module}.{name}: only numpy arrays and plain containers are allowed")


def restricted_loads(data: bytes) -> Any:
    """`pickle.loads` that can only build numpy arrays, dicts, lists, tuples and scalars."""
    try:
        return _RestrictedUnpickler(io.BytesIO(data)).load()
    except UnsafePickleError:
        raise
    except Exception as exc:  # truncated or corrupt files raise many different errors
        raise InvalidBufferError(f"not a readable pickle: {str(exc)[:200]}") from None


@dataclass
class Transitions:
    """A batch of transitions in time order (float64 arrays, boolean flags).

    `obs` / `next_obs` are the read-backs. `command` / `next_command`, when known (recorded by the
    service since migration 0004; FERMI's 2020 buffers lack them), are the normalised settings the
    env had commanded before and after the action: with stale read-backs they are where the machine
    really was, so agents that track commands learn from them (`states(track_commands=True)`).
    """

    obs: NDArray[np.float64]
    actions: NDArray[np.float64]
    rewards: NDArray[np.float64]
    next_obs: NDArray[np.float64]
    terminated: NDArray[np.bool_]
    truncated: NDArray[np.bool_]
    command: NDArray[np.float64] | None = None
    next_command: NDArray[np.float64] | None = None

    def __post_init__(self) -> None:
        n = len(self.rewards)
        for f in fields(self):
            value = getattr(self, f.name)
            if value is not None and len(value) != n:
                raise InvalidBufferError(f"'{f.name}' has {len(value)} rows, 'rewards' has {n}")
        if self.obs.ndim != 2 or self.next_obs.shape != self.obs.shape or self.actions.ndim != 2:
            raise InvalidBufferError("obs, next_obs and actions must be 2-D arrays, obs and next_obs of equal shape")
        if (self.command is None) != (self.next_command is None):
            raise InvalidBufferError("give both 'command' and 'next_command', or neither")
        if self.command is not None and self.next_command is not None and (
                self.command.shape != self.obs.shape or self.next_command.shape != self.obs.shape):
            raise InvalidBufferError("'command' and 'next_command' must have the shape of 'obs'")

    def __len__(self) -> int:
        return len(self.rewards)

    @property
    def has_commands(self) -> bool:
        return self.command is not None

    def states(self, track_commands: bool) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(state, next state) to learn from: the commanded settings when asked for and known, else
        the read-backs."""
        if track_commands and self.command is not None and self.next_command is not None:
            return self.command, self.next_command
        return self.obs, self.next_obs

    @classmethod
    def empty(cls, obs_dim: int, action_dim: int) -> Transitions:
        return cls(
            np.zeros((0, obs_dim)),
            np.zeros((0, action_dim)),
            np.zeros(0),
            np.zeros((0, obs_dim)),
            np.zeros(0, dtype=bool),
            np.zeros(0, dtype=bool),
        )

    def concat(self, other: Transitions) -> Transitions:
        """Both batches in order; the commands survive only when both (or an empty side) have them."""
        if not len(other):
            return self
        if not len(self):
            return other
        keep = self.has_commands and other.has_commands
        joined: dict[str, Any] = {
            f.name: None if f.name in COMMAND_FIELDS and not keep
            else np.concatenate([getattr(self, f.name), getattr(other, f.name)])
            for f in fields(self)
        }
        return Transitions(**joined)

    def slice(self, start: int | None = None, stop: int | None = None) -> Transitions:
        rows: dict[str, Any] = {f.name: None if (v := getattr(self, f.name)) is None else v[start:stop]
                                for f in fields(self)}
        return Transitions(**rows)


COMMAND_FIELDS = ("command", "next_command")


def transitions_from_fermi_dict(buffer: Any, max_values: int | None = None) -> Transitions:
    """Arrays obs1/acts/rews/obs2/done (the 2020 FERMI format) as `Transitions`.

    `max_values` bounds the numbers the arrays may hold in all, checked before any is converted."""
    if not isinstance(buffer, dict):
        raise InvalidBufferError(f"expected a dict of arrays, got {type(buffer).__name__}")
    missing = [key for key in FERMI_KEYS if key not in buffer]
    if missing:
        raise InvalidBufferError(f"missing key(s) {', '.join(missing)}; a FERMI buffer has {', '.join(FERMI_KEYS)}")
    check_decoded_size({key: buffer[key] for key in FERMI_KEYS}, max_values)
    arrays: dict[str, NDArray[np.float64]] = {}
    for key in FERMI_KEYS:
        try:
            arrays[key] = np.asarray(buffer[key], dtype=np.float64)
        except (TypeError, ValueError, OverflowError):  # numpy's message quotes the value: never pass it on
            raise InvalidBufferError(f"'{key}' must be a numeric array; it holds {value_kind(buffer[key])}") from None
    for key in FERMI_KEYS:
        if not np.all(np.isfinite(arrays[key])):
            raise InvalidBufferError(f"'{key}' contains NaN or infinite values")
    done = arrays["done"].reshape(-1) > 0.5
    if len(done) == 0:
        raise InvalidBufferError("the buffer holds no transitions ('done' is empty)")
    for key in ("obs1", "acts", "rews", "obs2"):
        rows = arrays[key].shape[0] if arrays[key].ndim else 1
        if rows != len(done):
            raise InvalidBufferError(f"'{key}' has {rows} rows and 'done' {len(done)}: "
                                     "every array needs one row per transition")
        if arrays[key].size == 0:
            raise InvalidBufferError(f"'{key}' has rows of no values")
    return Transitions(
        obs=arrays["obs1"].reshape(len(done), -1),
        actions=arrays["acts"].reshape(len(done), -1),
        rewards=arrays["rews"].reshape(-1),
        next_obs=arrays["obs2"].reshape(len(done), -1),
        terminated=done,
        truncated=np.zeros(len(done), dtype=bool),
    )


def value_kind(value: Any) -> str:
    """What a value is in a few words (type, dtype, shape or length), never its content: a refusal that
    quoted a 5 MB value made a 26 MB error."""
    if isinstance(value, np.ndarray):
        return f"an array of {value.dtype.str[:16]} with shape {value.shape[:8]}"
    if isinstance(value, (str, bytes, bytearray, list, tuple, dict)):
        return f"a {type(value).__name__} of length {len(value):,}"
    return f"a {type(value).__name__}"


def load_fermi_pickle(source: str | Path | bytes, max_values: int | None = None) -> Transitions:
    """Load a FERMI-style pickled replay buffer without letting the file run code (or, with
    `max_values`, expand beyond that many numbers)."""
    data = source if isinstance(source, bytes) else Path(source).read_bytes()
    return transitions_from_fermi_dict(restricted_loads(data), max_values=max_values)


def load_fermi_buffers(
    paths: Sequence[str | Path],
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]:
    """obs, actions, next_obs, intensity (1 + reward) and done of FERMI-style buffers, in time order.

    Buffers may overlap (the 2020 verification buffer holds the training buffer): a
    transition seen before is skipped. Files are read with the restricted unpickler.
    """
    seen: set[bytes] = set()
    rows: list[tuple[FloatArray, FloatArray, FloatArray, float, float]] = []
    for path in map(Path, paths):
        if not path.is_file():
            raise ValueError(f"no such data file: {path}")
        data = load_fermi_pickle(path)
        for i in range(len(data)):
            key = np.concatenate([data.obs[i], data.actions[i], [data.rewards[i]]]).tobytes()
            if key not in seen:
                seen.add(key)
                rows.append((data.obs[i], data.actions[i], data.next_obs[i], 1.0 + float(data.rewards[i]),
                             float(data.terminated[i])))
    if len(rows) < 30:
        raise ValueError(f"{len(rows)} distinct transitions: too few to fit a twin (at least 30)")
    obs, actions, next_obs = (np.asarray([row[k] for row in rows], dtype=np.float64) for k in range(3))
    intensity, done = (np.asarray([row[k] for row in rows], dtype=np.float64) for k in (3, 4))
    return obs, actions, next_obs, intensity, done
