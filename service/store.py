"""The SQL replay store: real transitions as they happen, imports, exports, audit and policies.

Every real transition is committed before the next action goes to the machine, so a
worker that dies loses at most the step in flight. Training reads a run's or a dataset's
transitions back in one query, straight into `agents.data.Transitions` arrays.
"""

from __future__ import annotations

import csv
import datetime as dt
import hashlib
import io
import itertools
import math
import zipfile
from collections.abc import Callable, Iterable, Sequence
from dataclasses import fields
from typing import Any

import numpy as np
from numpy.typing import NDArray
from sqlalchemy import Engine, func, insert, select, update
from sqlalchemy.orm import Session, sessionmaker

from agents.data import BufferTooLarge, InvalidBufferError, Transitions, load_fermi_pickle
from machine_interface.env import MachineEnv
from service.db.models import AuditEvent, Dataset, Episode, Policy, Run, TransitionRow, utcnow

F64 = np.dtype("<f8")
FORMATS = ("pickle", "npz", "csv")


class RunCancelled(Exception):
    """Raised inside a job when its run was asked to stop; the job ends the run as cancelled."""


def pack(values: Any) -> bytes:
    return np.ascontiguousarray(np.asarray(values, dtype=F64)).tobytes()


def unpack(data: bytes | None) -> NDArray[np.float64]:
    return np.frombuffer(data or b"", dtype=F64).copy()


def _column(blobs: Sequence[bytes], n: int) -> NDArray[np.float64]:
    """Rows of packed float64 vectors (all the same length) as one (n, d) array."""
    flat = np.frombuffer(b"".join(blobs), dtype=F64)
    return flat.reshape(n, -1).copy() if n else np.zeros((0, 0))


# -- recording ---------------------------------------------------------------------------------
class Recorder:
    """Writes one row per real step of a `MachineEnv` and commits it before the step returns.

    It wraps the env *instance's* `reset` and `step` rather than being a gymnasium wrapper
    because the classical optimisers drive `env.unwrapped` directly; this way nothing that
    moves the machine escapes the store. Before each action it checks the run's cancel flag.
    """

    def __init__(
        self,
        env: MachineEnv,
        sessions: sessionmaker[Session],
        run_id: int,
        machine: str,
        on_step: Callable[[dict[str, Any]], None] | None = None,
        durable: bool = True,
    ) -> None:
        self.env, self.sessions, self.run_id, self.machine = env, sessions, run_id, machine
        self.on_step = on_step
        engine: Engine = sessions.kw["bind"]
        # One connection for the recorder's life: a step costs its statements and one commit, no pool round trips.
        self.connection = engine.connect()
        if not durable and engine.dialect.name == "postgresql":
            # Commits stay atomic and visible before the next action; only the disk flush is deferred
            # (a PostgreSQL *server* crash may lose the last ~0.6 s; a worker crash loses nothing).
            self.connection.exec_driver_sql("SET synchronous_commit TO off")
            self.connection.commit()
        with sessions() as session:
            self.episode_index = session.scalar(select(func.count()).where(Episode.run_id == run_id)) or 0
            self.steps = session.scalar(select(func.count()).where(TransitionRow.run_id == run_id)) or 0
        self.episode_id: int | None = None
        self.episode_steps = 0
        self.last_obs: NDArray[np.float32] | None = None
        self._reset, self._step = env.reset, env.step
        env.reset = self.reset  # type: ignore[method-assign]
        env.step = self.step  # type: ignore[method-assign]

    def cancel_requested(self) -> bool:
        flag = self.connection.scalar(select(Run.cancel_requested).where(Run.id == self.run_id))
        self.connection.commit()
        return bool(flag)

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        if self.cancel_requested():
            raise RunCancelled()
        obs, info = self._reset(seed=seed, options=options)
        self.episode_id = self.connection.scalar(
            insert(Episode).values(
                run_id=self.run_id, index=self.episode_index, initial_intensity=float(info["intensity"]),
                final_intensity=float(info["intensity"]), success=bool(info["success"]), started_at=utcnow(),
            ).returning(Episode.id)
        )
        self.connection.commit()
        self.episode_index += 1
        self.episode_steps = 0
        self.last_obs = np.asarray(obs)
        return obs, info

    def step(self, action: Any) -> tuple[Any, Any, bool, bool, dict[str, Any]]:
        if self.cancel_requested():
            raise RunCancelled()
        if self.last_obs is None:
            raise RuntimeError("step() before reset()")
        obs, reward, terminated, truncated, info = self._step(action)
        now = utcnow()
        row = {
            "run_id": self.run_id, "episode_id": self.episode_id, "machine": self.machine, "step": self.episode_steps,
            "obs": pack(self.last_obs), "action": pack(np.asarray(action).reshape(-1)), "reward": float(reward),
            "next_obs": pack(obs), "terminated": bool(terminated), "truncated": bool(truncated),
            "raw_actuators": pack(info["raw_actuators"]), "intensity": float(info["intensity"]),
            "shots": pack(info.get("shots") or []), "source": "real", "time": now,
            "learnable": bool(info.get("learnable", True)),
        }
        self.episode_steps += 1
        self.connection.execute(insert(TransitionRow), [row])
        self.connection.execute(
            update(Episode).where(Episode.id == self.episode_id).values(
                length=self.episode_steps, final_intensity=float(info["intensity"]), success=bool(info["success"]),
                ended_at=now if (terminated or truncated) else None,
            )
        )
        self.connection.commit()
        self.steps += 1
        self.last_obs = np.asarray(obs)
        if self.on_step is not None:
            self.on_step(info)
        return obs, reward, terminated, truncated, info

    def uninstall(self) -> None:
        self.env.reset, self.env.step = self._reset, self._step  # type: ignore[method-assign]
        self.connection.close()


class AuditListener:
    """A `SafeMachine` write listener: one committed audit row per actuator write."""

    def __init__(
        self, sessions: sessionmaker[Session], machine: str, run_id: int | None, api_key_name: str | None
    ) -> None:
        self.sessions, self.machine, self.run_id, self.api_key_name = sessions, machine, run_id, api_key_name

    def __call__(self, old: NDArray[np.float64], new: NDArray[np.float64]) -> None:
        with self.sessions() as session:
            session.add(AuditEvent(
                machine=self.machine, run_id=self.run_id, api_key_name=self.api_key_name,
                old_raw=[float(v) for v in old], new_raw=[float(v) for v in new],
            ))
            session.commit()


# -- loading for training ----------------------------------------------------------------------
def load_transitions(
    engine: Engine,
    *,
    run_ids: Iterable[int] | None = None,
    dataset_ids: Iterable[int] | None = None,
    machine: str | None = None,
    source: str | None = None,
    learnable_only: bool = False,
    after_id: int | None = None,
) -> Transitions:
    """All matching transitions in insertion order, as arrays, with one query.

    `learnable_only` leaves out steps the safety layer paused (beam off): training uses it.
    """
    query = select(
        TransitionRow.obs, TransitionRow.action, TransitionRow.reward, TransitionRow.next_obs,
        TransitionRow.terminated, TransitionRow.truncated,
    ).order_by(TransitionRow.id)
    if run_ids is not None:
        query = query.where(TransitionRow.run_id.in_(list(run_ids)))
    if dataset_ids is not None:
        query = query.where(TransitionRow.dataset_id.in_(list(dataset_ids)))
    if machine is not None:
        query = query.where(TransitionRow.machine == machine)
    if source is not None:
        query = query.where(TransitionRow.source == source)
    if learnable_only:
        query = query.where(TransitionRow.learnable.is_(True))
    if after_id is not None:
        query = query.where(TransitionRow.id > after_id)
    if engine.dialect.name == "postgresql":
        # psycopg's binary protocol hands bytea over as-is (no hex text to decode): ~2x faster for 100k rows.
        compiled = query.compile(dialect=engine.dialect, compile_kwargs={"render_postcompile": True})
        raw = engine.raw_connection()
        try:
            cursor = raw.cursor(binary=True)
            cursor.execute(str(compiled), compiled.params)
            rows = cursor.fetchall()
        finally:
            raw.close()
    else:
        with engine.connect() as connection:
            rows = list(connection.execute(query).all())
    n = len(rows)
    if n == 0:
        return Transitions.empty(4, 4)
    obs, actions, rewards, next_obs, terminated, truncated = zip(*rows, strict=True)
    return Transitions(
        obs=_column(obs, n), actions=_column(actions, n), rewards=np.asarray(rewards, dtype=np.float64),
        next_obs=_column(next_obs, n), terminated=np.asarray(terminated, dtype=bool),
        truncated=np.asarray(truncated, dtype=bool),
    )


# -- imports -----------------------------------------------------------------------------------
def insert_transitions(
    engine: Engine, data: Transitions, *, dataset_id: int | None = None, machine: str | None = None,
    source: str = "imported", run_id: int | None = None,
) -> int:
    """Bulk insert in one transaction (PostgreSQL: binary COPY, ~30 % faster than text; elsewhere: executemany)."""
    n = len(data)
    if n == 0:
        return 0
    now = utcnow()
    obs = np.ascontiguousarray(data.obs, dtype=F64)
    actions = np.ascontiguousarray(data.actions, dtype=F64)
    next_obs = np.ascontiguousarray(data.next_obs, dtype=F64)
    rewards = data.rewards.astype(float).tolist()
    terminated = data.terminated.astype(bool).tolist()
    truncated = data.truncated.astype(bool).tolist()
    columns = ("run_id", "dataset_id", "machine", "step", "obs", "action", "reward", "next_obs", "terminated",
               "truncated", "source", "time")
    # a generator: a row's bytes exist only while it is written, not a second copy of the whole dataset
    records = (
        (run_id, dataset_id, machine, i, obs[i].tobytes(), actions[i].tobytes(), rewards[i], next_obs[i].tobytes(),
         terminated[i], truncated[i], source, now)
        for i in range(n)
    )
    if engine.dialect.name == "postgresql":
        raw = engine.raw_connection()
        try:
            cursor = raw.cursor()
            with cursor.copy(f"COPY transitions ({', '.join(columns)}) FROM STDIN (FORMAT BINARY)") as copy:
                copy.set_types(["int4", "int4", "varchar", "int4", "bytea", "bytea", "float8", "bytea", "bool", "bool",
                                "varchar", "timestamptz"])
                for record in records:
                    copy.write_row(record)
            raw.commit()
        finally:
            raw.close()
    else:
        with engine.begin() as connection:
            while chunk := [dict(zip(columns, r, strict=True)) for r in itertools.islice(records, 10_000)]:
                connection.execute(insert(TransitionRow), chunk)
    return n


def create_dataset(
    engine: Engine,
    sessions: sessionmaker[Session],
    name: str,
    content: bytes,
    filename: str,
    machine: str | None = None,
    *,
    actuators: int | None = None,
    max_values: int | None = None,
) -> Dataset:
    """Parse an uploaded buffer (pickle, .npz or CSV) and store it as a dataset of imported transitions.

    Everything is checked before anything is stored: the decoded size (`max_values` numbers, before
    decoding), the values, and with `actuators` (the machine's count) the observation and action widths.
    """
    fmt = detect_format(filename)
    data = read_buffer(content, fmt, max_values=max_values)
    if actuators is not None:
        check_width(data, actuators, f"machine '{machine}'" if machine else "the machine")
    with sessions() as session:
        dataset = Dataset(name=name, machine=machine, format=fmt, n_transitions=len(data),
                          sha256=hashlib.sha256(content).hexdigest())
        session.add(dataset)
        session.commit()
    insert_transitions(engine, data, dataset_id=dataset.id, machine=machine)
    return dataset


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


def dataset_width(session: Session, dataset_id: int) -> tuple[int, int] | None:
    """Observation and action widths of a stored dataset (from its first transition; None if it has none)."""
    row = session.execute(select(TransitionRow.obs, TransitionRow.action).where(TransitionRow.dataset_id == dataset_id)
                          .order_by(TransitionRow.id).limit(1)).first()
    if row is None:
        return None
    return len(row.obs) // F64.itemsize, len(row.action) // F64.itemsize


NPZ_KEYS = tuple(f.name for f in fields(Transitions))


def to_npz(data: Transitions) -> bytes:
    out = io.BytesIO()
    np.savez(out, **{key: getattr(data, key) for key in NPZ_KEYS})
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
    from agents.data import FERMI_KEYS, transitions_from_fermi_dict

    try:
        with np.load(io.BytesIO(content), allow_pickle=False) as archive:
            names = set(archive.files)
            fermi = all(key in names for key in FERMI_KEYS)
            keys = FERMI_KEYS if fermi else NPZ_KEYS
            missing = [key for key in keys if key not in names]
            if missing:
                raise InvalidBufferError(f".npz lacks {', '.join(missing)}; expected {', '.join(NPZ_KEYS)}")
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
    try:
        out = Transitions(
            obs=np.asarray(arrays["obs"], dtype=np.float64), actions=np.asarray(arrays["actions"], dtype=np.float64),
            rewards=np.asarray(arrays["rewards"], dtype=np.float64).reshape(-1),
            next_obs=np.asarray(arrays["next_obs"], dtype=np.float64),
            terminated=np.asarray(arrays["terminated"]).astype(bool).reshape(-1),
            truncated=np.asarray(arrays["truncated"]).astype(bool).reshape(-1),
        )
    except (TypeError, ValueError) as exc:
        if isinstance(exc, InvalidBufferError):
            raise
        raise InvalidBufferError(f"arrays are not numeric: {exc}") from None
    for key in ("obs", "actions", "rewards", "next_obs"):
        if not np.all(np.isfinite(getattr(out, key))):
            raise InvalidBufferError(f"'{key}' contains NaN or infinite values")
    return out


def csv_header(obs_dim: int, action_dim: int) -> list[str]:
    return (
        [f"obs_{i}" for i in range(obs_dim)] + [f"action_{i}" for i in range(action_dim)] + ["reward"]
        + [f"next_obs_{i}" for i in range(obs_dim)] + ["terminated", "truncated"]
    )


def to_csv(data: Transitions) -> str:
    """CSV with `repr` floats: shortest text that reads back to the identical float64."""
    out = io.StringIO()
    writer = csv.writer(out, lineterminator="\n")
    obs_dim, action_dim = data.obs.shape[1], data.actions.shape[1]
    writer.writerow(csv_header(obs_dim, action_dim))
    for i in range(len(data)):
        writer.writerow(
            [repr(float(v)) for v in data.obs[i]] + [repr(float(v)) for v in data.actions[i]]
            + [repr(float(data.rewards[i]))] + [repr(float(v)) for v in data.next_obs[i]]
            + [int(data.terminated[i]), int(data.truncated[i])]
        )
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
    expected = csv_header(obs_dim, action_dim)
    if header != expected or obs_dim == 0 or action_dim == 0:
        raise InvalidBufferError(f"CSV header must be {','.join(csv_header(4, 4))} (any obs/action width)")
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
    return _validated({
        "obs": rows[:, :a], "actions": rows[:, a:b], "rewards": rows[:, b], "next_obs": rows[:, c:c + obs_dim],
        "terminated": rows[:, -2] > 0.5, "truncated": rows[:, -1] > 0.5,
    })


# -- policies ----------------------------------------------------------------------------------
def save_policy(
    session: Session, *, machine: str, algorithm: str, weights: bytes, run_id: int | None, kind: str, steps: int,
    metrics: dict[str, Any] | None = None,
) -> Policy:
    policy = Policy(
        machine=machine, algorithm=algorithm, weights=weights, sha256=hashlib.sha256(weights).hexdigest(),
        run_id=run_id, kind=kind, steps=steps, metrics=metrics or {},
    )
    session.add(policy)
    session.flush()
    return policy


def activate_policy(session: Session, policy: Policy) -> None:
    """Make `policy` the one active policy of its machine (the partial unique index guards the rule)."""
    current = update(Policy).where(Policy.machine == policy.machine, Policy.active.is_(True))
    session.execute(current.values(active=False))
    session.flush()
    policy.active = True
    session.flush()


def active_policy(session: Session, machine: str) -> Policy | None:
    return session.scalar(select(Policy).where(Policy.machine == machine, Policy.active.is_(True)))


def iso(value: dt.datetime | None) -> str | None:
    return value.isoformat() if value else None
