"""The replay store's rows as arrays: one query out (`load_transitions`), one bulk insert in.

Training reads a run's, a dataset's or a machine's transitions back straight into
`agents.data.Transitions`, with the commanded settings wherever they were recorded.
"""

from __future__ import annotations

import itertools
from collections.abc import Iterable
from typing import Any

import numpy as np
from sqlalchemy import Engine, insert, select

from agents.data import Transitions
from service.db.models import TransitionRow, utcnow
from service.store.codec import F64, column


def load_transitions(
    engine: Engine,
    *,
    run_ids: Iterable[int] | None = None,
    dataset_ids: Iterable[int] | None = None,
    machine: str | None = None,
    source: str | None = None,
    learnable_only: bool = False,
    after_id: int | None = None,
    until_id: int | None = None,
) -> Transitions:
    """All matching transitions in insertion order, as arrays, with one query.

    `learnable_only` leaves out steps the safety layer paused (beam off): training uses it. `after_id` and
    `until_id` bound the row ids (a run's tail after its checkpoint; a machine's store as it was at a time).
    The commanded settings come back when any row has them; a row recorded without them (before
    migration 0004, or imported) takes its read-backs in their place.
    """
    query = select(
        TransitionRow.obs, TransitionRow.action, TransitionRow.reward, TransitionRow.next_obs,
        TransitionRow.terminated, TransitionRow.truncated, TransitionRow.command, TransitionRow.next_command,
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
    if until_id is not None:
        query = query.where(TransitionRow.id <= until_id)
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
    obs, actions, rewards, next_obs, terminated, truncated, command, next_command = zip(*rows, strict=True)
    data = Transitions(
        obs=column(obs, n), actions=column(actions, n), rewards=np.asarray(rewards, dtype=np.float64),
        next_obs=column(next_obs, n), terminated=np.asarray(terminated, dtype=bool),
        truncated=np.asarray(truncated, dtype=bool),
    )
    if all(c is not None for c in command):
        data.command, data.next_command = column(command, n), column(next_command, n)
    elif any(c is not None for c in command):
        data.command = column([bytes(c) if c is not None else data.obs[i].astype(F64).tobytes()
                               for i, c in enumerate(command)], n)
        data.next_command = column([bytes(c) if c is not None else data.next_obs[i].astype(F64).tobytes()
                                    for i, c in enumerate(next_command)], n)
    return data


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
    commands = (None if data.command is None or data.next_command is None else
                (np.ascontiguousarray(data.command, dtype=F64), np.ascontiguousarray(data.next_command, dtype=F64)))
    rewards = data.rewards.astype(float).tolist()
    terminated = data.terminated.astype(bool).tolist()
    truncated = data.truncated.astype(bool).tolist()
    columns = ("run_id", "dataset_id", "machine", "step", "obs", "action", "reward", "next_obs", "terminated",
               "truncated", "source", "time", "command", "next_command")

    def command_bytes(i: int) -> tuple[bytes | None, bytes | None]:
        return (None, None) if commands is None else (commands[0][i].tobytes(), commands[1][i].tobytes())

    # a generator: a row's bytes exist only while it is written, not a second copy of the whole dataset
    records: Iterable[tuple[Any, ...]] = (
        (run_id, dataset_id, machine, i, obs[i].tobytes(), actions[i].tobytes(), rewards[i], next_obs[i].tobytes(),
         terminated[i], truncated[i], source, now, *command_bytes(i))
        for i in range(n)
    )
    if engine.dialect.name == "postgresql":
        raw = engine.raw_connection()
        try:
            cursor = raw.cursor()
            with cursor.copy(f"COPY transitions ({', '.join(columns)}) FROM STDIN (FORMAT BINARY)") as copy:
                copy.set_types(["int4", "int4", "varchar", "int4", "bytea", "bytea", "float8", "bytea", "bool", "bool",
                                "varchar", "timestamptz", "bytea", "bytea"])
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
