"""Import and export formats of transitions: FERMI pickles (import only), .npz and CSV.

Every reader checks sizes before decoding (a small file must not expand to gigabytes) and
values after; none unpickles anything but plain arrays. The commanded settings travel in
.npz (`command`, `next_command`) and CSV (`command_i`, `next_command_i`) when a dataset has them.
"""

from __future__ import annotations

import csv
import io
import math
import zipfile
from collections.abc import Sequence
from typing import Any

import numpy as np

from agents.data import (
    FERMI_KEYS,
    BufferTooLarge,
    InvalidBufferError,
    Transitions,
    load_fermi_pickle,
    transitions_from_fermi_dict,
)

FORMATS = ("pickle", "npz", "csv")
NPZ_KEYS = ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")
COMMAND_KEYS = ("command", "next_command")


def detect_format(filename: str) -> str:
    lower = filename.lower()
    if lower.endswith((".pkl", ".pickle")):
        return "pickle"
    if lower.endswith(".npz"):
        return "npz"
    if lower.endswith(".csv"):
        return "csv"
    raise InvalidBufferError(f"cannot tell the format of '{filename}': use .pkl/.pickle, .npz or .csv")


def read_buffer(content: bytes, fmt: str, max_values: int | None = None) -> Transitions:
    """Decode a buffer file; with `max_values`, one that would hold more numbers is refused before decoding."""
    if fmt == "pickle":
        return load_fermi_pickle(content, max_values=max_values)
    if fmt == "npz":
        return from_npz(content, max_values=max_values)
    if fmt == "csv":
        return from_csv(content, max_values=max_values)
    raise InvalidBufferError(f"unknown format '{fmt}'; one of {', '.join(FORMATS)}")


def check_width(data: Transitions, actuators: int, machine: str) -> None:
    """A machine's transitions have one observation and one action value per actuator."""
    obs, act = data.obs.shape[1], data.actions.shape[1]
    if obs != actuators or act != actuators:
        raise InvalidBufferError(f"{machine} has {actuators} actuators, so {actuators} observation and action "
                                 f"values per transition; the file has {obs} observation and {act} action values")


# -- .npz -------------------------------------------------------------------------------------
def to_npz(data: Transitions) -> bytes:
    out = io.BytesIO()
    keys = NPZ_KEYS + (COMMAND_KEYS if data.has_commands else ())
    np.savez(out, **{key: getattr(data, key) for key in keys})
    return out.getvalue()


def _npz_values(content: bytes, keys: Sequence[str]) -> int:
    """Numbers the members `keys` of an .npz hold, from their .npy headers alone (a few bytes of each
    member are decompressed: a 584 KB file used to expand to 600 MB before anything was checked)."""
    total = 0
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        names = set(archive.namelist())
        for key in keys:
            with archive.open(f"{key}.npy" if f"{key}.npy" in names else key) as member:
                version = np.lib.format.read_magic(member)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(member)
                elif version == (2, 0):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(member)
                else:
                    raise InvalidBufferError(f"'{key}': .npy format {version} is not a plain array")
            total += math.prod(shape) * math.prod(dtype.shape)
    return total


def from_npz(content: bytes, max_values: int | None = None) -> Transitions:
    """`.npz` with the `Transitions` field names (or the FERMI keys); never unpickles objects.

    Only the members it needs are read, and with `max_values` only after their headers say they fit."""
    try:
        with np.load(io.BytesIO(content), allow_pickle=False) as archive:
            names = set(archive.files)
            fermi = all(key in names for key in FERMI_KEYS)
            keys: tuple[str, ...] = FERMI_KEYS if fermi else NPZ_KEYS
            missing = [key for key in keys if key not in names]
            if missing:
                raise InvalidBufferError(f".npz lacks {', '.join(missing)}; expected {', '.join(NPZ_KEYS)}")
            if not fermi and all(key in names for key in COMMAND_KEYS):
                keys = keys + COMMAND_KEYS
            if max_values is not None and (total := _npz_values(content, keys)) > max_values:
                raise BufferTooLarge(f"the .npz would decode to {total:,} numbers, more than the "
                                     f"{max_values:,} allowed")
            arrays = {key: archive[key] for key in keys}
    except InvalidBufferError:
        raise
    except ValueError as exc:
        raise InvalidBufferError(f"not a plain-array .npz file: {exc}") from None
    except Exception as exc:
        raise InvalidBufferError(f"not a readable .npz file: {exc}") from None
    if fermi:
        return transitions_from_fermi_dict(arrays)
    return _validated(arrays)


def _validated(arrays: dict[str, Any]) -> Transitions:
    def floats(key: str) -> Any:
        return None if key not in arrays else np.asarray(arrays[key], dtype=np.float64)

    try:
        out = Transitions(
            obs=floats("obs"), actions=floats("actions"), rewards=floats("rewards").reshape(-1),
            next_obs=floats("next_obs"),
            terminated=np.asarray(arrays["terminated"]).astype(bool).reshape(-1),
            truncated=np.asarray(arrays["truncated"]).astype(bool).reshape(-1),
            command=floats("command"), next_command=floats("next_command"),
        )
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidBufferError):
            raise
        raise InvalidBufferError(f"arrays are not numeric: {exc}") from None
    for key in ("obs", "actions", "rewards", "next_obs", *COMMAND_KEYS):
        value = getattr(out, key)
        if value is not None and not np.all(np.isfinite(value)):
            raise InvalidBufferError(f"'{key}' contains NaN or infinite values")
    return out


# -- CSV --------------------------------------------------------------------------------------
def csv_header(obs_dim: int, action_dim: int, commands: bool = False) -> list[str]:
    header = (
        [f"obs_{i}" for i in range(obs_dim)] + [f"action_{i}" for i in range(action_dim)] + ["reward"]
        + [f"next_obs_{i}" for i in range(obs_dim)] + ["terminated", "truncated"]
    )
    if commands:
        header += [f"command_{i}" for i in range(obs_dim)] + [f"next_command_{i}" for i in range(obs_dim)]
    return header


def to_csv(data: Transitions) -> str:
    """CSV with `repr` floats: shortest text that reads back to the identical float64."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    obs_dim, action_dim = data.obs.shape[1], data.actions.shape[1]
    writer.writerow(csv_header(obs_dim, action_dim, data.has_commands))
    for i in range(len(data)):
        row: list[Any] = (
            [repr(float(v)) for v in data.obs[i]] + [repr(float(v)) for v in data.actions[i]]
            + [repr(float(data.rewards[i]))] + [repr(float(v)) for v in data.next_obs[i]]
            + [int(data.terminated[i]), int(data.truncated[i])]
        )
        if data.command is not None and data.next_command is not None:
            row += [repr(float(v)) for v in data.command[i]] + [repr(float(v)) for v in data.next_command[i]]
        writer.writerow(row)
    return out.getvalue()


def from_csv(content: bytes, max_values: int | None = None) -> Transitions:
    """CSV as `to_csv` writes it. The rows go straight into one float64 array, sized from the line count
    and the header (and refused beyond `max_values` numbers) before any row is parsed."""
    try:
        text = content.decode("utf-8")
    except UnicodeDecodeError:
        raise InvalidBufferError("CSV is not UTF-8 text") from None
    reader = csv.reader(io.StringIO(text))
    header = next(reader, None)
    if not header:
        raise InvalidBufferError("CSV is empty")
    obs_dim = sum(1 for h in header if h.startswith("obs_"))
    action_dim = sum(1 for h in header if h.startswith("action_"))
    commands = any(h.startswith("command_") for h in header)
    expected = csv_header(obs_dim, action_dim, commands)
    if header != expected or obs_dim == 0 or action_dim == 0:
        raise InvalidBufferError(f"CSV header must be {','.join(csv_header(4, 4))} (any obs/action width; "
                                 "optionally command_i and next_command_i after them)")
    width = len(expected)
    most = text.count("\n") + 1  # at least as many lines as rows (a quoted value may hold a newline)
    if max_values is not None and (most - 1) * width > max_values:
        raise BufferTooLarge(f"the CSV would decode to up to {(most - 1) * width:,} numbers, more than the "
                             f"{max_values:,} allowed")
    values = np.empty((most, width), dtype=np.float64)
    n = 0
    for row in reader:
        if len(row) != width:
            raise InvalidBufferError(f"CSV row {n + 1} has {len(row)} values; the header has {width}")
        try:
            values[n] = [float(v) for v in row]
        except ValueError as exc:
            raise InvalidBufferError(f"CSV row {n + 1} has a non-numeric value: {exc}") from None
        n += 1
    rows = values[:n]
    a, b, c = obs_dim, obs_dim + action_dim, obs_dim + action_dim + 1
    flags = c + obs_dim
    arrays: dict[str, Any] = {
        "obs": rows[:, :a], "actions": rows[:, a:b], "rewards": rows[:, b], "next_obs": rows[:, c:flags],
        "terminated": rows[:, flags] > 0.5, "truncated": rows[:, flags + 1] > 0.5,
    }
    if commands:
        start = flags + 2
        arrays["command"] = rows[:, start:start + obs_dim]
        arrays["next_command"] = rows[:, start + obs_dim:start + 2 * obs_dim]
    return _validated(arrays)
