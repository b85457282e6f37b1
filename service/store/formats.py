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
from collections import Counter
from collections.abc import Sequence
from typing import IO, Any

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


NPY_HEADER_LIMIT = 10_000  # bytes of .npy header read before its end is found (numpy's own default)


def _npz_members(archive: zipfile.ZipFile) -> dict[str, zipfile.ZipInfo]:
    """The archive's members by name, refused when a loader could take another member than the one checked:
    duplicate names, or names that are not `<key>.npy` (numpy's loader maps `obs` and `obs.npy` to one key)."""
    infos = archive.infolist()
    names = [info.filename for info in infos]
    duplicates = sorted(name for name, count in Counter(names).items() if count > 1)
    if duplicates:
        raise InvalidBufferError(f".npz has duplicate members: {_listed(duplicates)}")
    odd = [name for name in names if not name.endswith(".npy") or "/" in name or name == ".npy"]
    if odd:
        raise InvalidBufferError(f".npz may hold only <key>.npy members; it also holds {_listed(odd)}")
    return {name[:-4]: info for name, info in zip(names, infos, strict=True)}


def _listed(names: Sequence[str], most: int = 5) -> str:
    """A few names, each cut short: an error names what is wrong, it never repeats an upload."""
    shown = ", ".join(repr(name[:64]) for name in names[:most])
    return shown + (f" and {len(names) - most} more" if len(names) > most else "")


def _npy_header(member: IO[bytes], key: str) -> tuple[tuple[int, ...], np.dtype[Any], bool]:
    """Shape, dtype and order from a .npy header, or a refusal naming the member (plain numbers only)."""
    try:
        version = np.lib.format.read_magic(member)
        if version == (1, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_1_0(member, max_header_size=NPY_HEADER_LIMIT)
        elif version == (2, 0):
            shape, fortran, dtype = np.lib.format.read_array_header_2_0(member, max_header_size=NPY_HEADER_LIMIT)
        else:
            raise InvalidBufferError(f"'{key}.npy': .npy format {version} is not a plain array")
    except InvalidBufferError:
        raise
    except Exception:
        raise InvalidBufferError(f"'{key}.npy' has no readable .npy header") from None
    if dtype.kind not in "biuf" or dtype.shape != () or dtype.names is not None:
        raise InvalidBufferError(f"'{key}.npy' holds {dtype.kind!r}-kind values ({dtype.str[:16]}); "
                                 "only plain numbers are read")
    return tuple(shape), dtype, bool(fortran)


def _read_npz(content: bytes, max_values: int | None) -> dict[str, Any]:
    """The arrays an .npz import needs, each read from the very member whose header and sizes were checked.

    Before any data is decompressed: the names are unambiguous (`_npz_members`), every header is plain
    numbers, the values of all members fit `max_values`, and each member's decompressed size as the zip
    directory states it is exactly its header plus the data its shape needs (a member that says one shape
    and holds more is refused). The zip reader never inflates past that stated size."""
    with zipfile.ZipFile(io.BytesIO(content)) as archive:
        members = _npz_members(archive)
        fermi = all(key in members for key in FERMI_KEYS)
        keys: tuple[str, ...] = FERMI_KEYS if fermi else NPZ_KEYS
        missing = [key for key in keys if key not in members]
        if missing:
            raise InvalidBufferError(f".npz lacks {', '.join(missing)}; expected {', '.join(NPZ_KEYS)}")
        if not fermi and all(key in members for key in COMMAND_KEYS):
            keys = keys + COMMAND_KEYS
        headers: dict[str, tuple[tuple[int, ...], np.dtype[Any], bool, int]] = {}
        total = 0
        for key in keys:
            info = members[key]
            with archive.open(info) as member:
                shape, dtype, fortran = _npy_header(member, key)
                header_bytes = member.tell()
            values = math.prod(shape)
            data_bytes = values * dtype.itemsize
            if info.file_size != header_bytes + data_bytes:
                raise InvalidBufferError(
                    f"'{key}.npy' says shape {shape[:8]} of {dtype.str} ({data_bytes:,} bytes of data) but the "
                    f"archive says it decompresses to {info.file_size:,} bytes with a {header_bytes}-byte header")
            headers[key] = (shape, dtype, fortran, header_bytes)
            total += values
        if max_values is not None and total > max_values:
            raise BufferTooLarge(f"the .npz would decode to {total:,} numbers, more than the {max_values:,} allowed")
        arrays: dict[str, Any] = {}
        for key in keys:
            shape, dtype, fortran, header_bytes = headers[key]
            data = _member_data(archive, members[key], header_bytes, key)
            arrays[key] = np.frombuffer(data, dtype=dtype).reshape(shape, order="F" if fortran else "C")
    return arrays


def _member_data(archive: zipfile.ZipFile, info: zipfile.ZipInfo, header_bytes: int, key: str) -> bytearray:
    """A member's data after its header, read in chunks into one writable buffer (np.load's arrays are
    writable; one buffer, not a copy of a copy: peak memory is the data once)."""
    data = bytearray(info.file_size - header_bytes)
    view, done = memoryview(data), 0
    with archive.open(info) as member:
        member.seek(header_bytes)
        while done < len(data):
            chunk = member.read(min(1 << 20, len(data) - done))
            if not chunk:
                raise InvalidBufferError(f"'{key}.npy' ends early: {done:,} of {len(data):,} bytes")
            view[done:done + len(chunk)] = chunk
            done += len(chunk)
    return data


def from_npz(content: bytes, max_values: int | None = None) -> Transitions:
    """`.npz` with the `Transitions` field names (or the FERMI keys); never unpickles objects.

    Only the members it needs are read, by their exact names, and only after their headers and sizes
    say they fit (`_read_npz`)."""
    try:
        arrays = _read_npz(content, max_values)
    except InvalidBufferError:
        raise
    except Exception as exc:  # a corrupt archive: zipfile and zlib raise many kinds; the kind, never the data
        raise InvalidBufferError(f"not a readable .npz file ({type(exc).__name__})") from None
    if all(key in arrays for key in FERMI_KEYS):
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
    # newline="": the csv module itself splits \n, \r\n and a lone \r (old Mac files) and keeps a quoted newline
    reader = csv.reader(io.StringIO(text, newline=""))
    try:
        header = next(reader, None)
    except csv.Error as exc:
        raise InvalidBufferError(f"CSV line {reader.line_num} is malformed: {exc}") from None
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
    # at least as many lines as rows (a quoted value may hold a line break): \n, \r\n and lone \r each end one
    most = text.count("\n") + text.count("\r") - text.count("\r\n") + (not text.endswith(("\n", "\r")))
    if max_values is not None and (most - 1) * width > max_values:
        raise BufferTooLarge(f"the CSV would decode to up to {(most - 1) * width:,} numbers, more than the "
                             f"{max_values:,} allowed")
    values = np.empty((most, width), dtype=np.float64)
    n = 0
    while True:
        try:
            row = next(reader, None)
        except csv.Error as exc:  # an over-long field (csv.field_size_limit), a stray quote at the end
            raise InvalidBufferError(f"CSV line {reader.line_num} is malformed: {exc}") from None
        if row is None:
            break
        if len(row) != width:
            raise InvalidBufferError(f"CSV row {n + 1} (line {reader.line_num}) has {len(row)} values; "
                                     f"the header has {width}")
        try:
            values[n] = [float(v) for v in row]
        except ValueError:
            column = next(i for i, v in enumerate(row) if not _is_float(v))
            raise InvalidBufferError(f"CSV row {n + 1} (line {reader.line_num}) has a non-numeric value in "
                                     f"column '{expected[column]}'") from None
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


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True
