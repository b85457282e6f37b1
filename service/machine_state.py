"""One state per simulated machine across processes, kept in SQL; and explicit fault injection.

Chosen over Redis and over a simulator process:
- Redis here runs without persistence: a restart would put every simulated machine back at its
  reference, as if the machine forgot where it was; the fencing tokens are in SQL for the same reason.
- The audit log, the runs and the fencing tokens are in SQL already: the state that `/state`
  reports and the audit rows that moved it are in one database, so they cannot disagree after a
  restart of anything but that database.
- A simulator served as its own process would be one more service to run, monitor and restart for
  every deployment and test; the row costs one short transaction per machine call.
Real adapters (TANGO, EPICS) keep their state in the machine and are never wrapped.

Every access to a shared machine is one transaction: increment `version` (which row-locks it on
PostgreSQL and takes the write lock on SQLite, so accesses from all processes are serialised), read
the snapshot, run the call, write the snapshot back, commit. A run's actuator write does this inside
the fencing guard's transaction (service.db.ambient): the new setting and its audit row commit together.

A look that is not a run's step (`read_machine`: `GET /machines/{name}/state`, the live view's sampler)
is not such a transaction: one SELECT of the snapshot (no row lock, no write, no commit to flush; on
PostgreSQL and on SQLite in WAL mode it does not wait for a writer's open transaction), the reads on a
private copy of the simulator (machine_interface.shared.Observer, which says why a look draws its own
noise). Before, a state GET was three locking, durable write transactions (one per machine call) that
queued behind a training's steps and made them queue behind it.
"""

from __future__ import annotations

import json
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import numpy as np
from pydantic import BaseModel, Field
from sqlalchemy import Connection, Engine, insert, select, update
from sqlalchemy.exc import DBAPIError, IntegrityError

from machine_interface.config import AnyMachineConfig, make_env, open_machine
from machine_interface.env import MachineEnv
from machine_interface.errors import BeamUnavailable
from machine_interface.protocol import FloatArray, ObjectiveReading
from machine_interface.safety import SafeMachine
from machine_interface.shared import ObservedMachine, Observer, SharedMachine, State
from service.db.ambient import current
from service.db.models import AuditEvent, MachineStateRow, utcnow

T = TypeVar("T")
PEEK_CONNECTIONS = 8  # a store's autocommit connections for its looks: concurrent peeks beyond wait for one


class SqlStateStore:
    """`machine_interface.shared.StateStore` on the service database (one connection per store)."""

    def __init__(self, engine: Engine, backend: str = "", durable: bool = True) -> None:
        self.engine, self.backend, self.durable = engine, backend, durable
        self._connection: Connection | None = None
        self._peek_connections: list[Connection] = []  # idle ones, at most PEEK_CONNECTIONS
        self._peek_guard = threading.Lock()
        self._peek_slots = threading.BoundedSemaphore(PEEK_CONNECTIONS)

    def _connect(self) -> Connection:
        if self._connection is None or self._connection.closed:
            self._connection = self.engine.connect()
            if not self.durable and self.engine.dialect.name == "postgresql":
                # as the Recorder: atomic and visible at once, only the disk flush deferred
                self._connection.exec_driver_sql("SET synchronous_commit TO off")
                self._connection.commit()
        return self._connection

    def transact(self, machine: str, body: Callable[[State | None], tuple[State, T]]) -> T:
        ambient = current()
        if ambient is not None and ambient.connection.engine.url == self.engine.url:
            # inside a guarded write: the state commits with the write's audit row (service.db.ambient)
            result, state = self._run(ambient.connection, machine, body)
            ambient.after_rollback.append(lambda: self._store(machine, state))
            return result
        connection = self._connect()
        try:
            result, _ = self._run(connection, machine, body)
            connection.commit()
        except BaseException:
            connection.rollback()
            raise
        return result

    def _run(self, connection: Connection, machine: str,
             body: Callable[[State | None], tuple[State, T]]) -> tuple[T, State]:
        """Lock the row (create it the first time), run `body` on its state, write the new state back."""
        locked = connection.execute(update(MachineStateRow).where(MachineStateRow.machine == machine)
                                    .values(version=MachineStateRow.version + 1)).rowcount
        if not locked:
            connection.execute(insert(MachineStateRow).values(machine=machine, backend=self.backend, state=None,
                                                              version=1))
        stored = connection.scalar(select(MachineStateRow.state).where(MachineStateRow.machine == machine))
        state, result = body(json.loads(stored) if stored else None)
        connection.execute(update(MachineStateRow).where(MachineStateRow.machine == machine)
                           .values(state=json.dumps(state), updated_at=utcnow()))
        return result, state

    def peek(self, machine: str) -> State | None:
        """The stored state as it is: one SELECT, no lock, nothing written. On an autocommit connection of
        the store's own (one round trip: no pool pre-ping, BEGIN or ROLLBACK around it), opened again once
        if the database dropped it. Up to PEEK_CONNECTIONS peeks run at once, each on a connection of its
        own (kept open for the next); more wait for one. With a single connection under a lock, the state
        GETs of a process queued on it one round trip at a time, each holding a thread-pool thread; opening
        a connection per extra peek instead (tried first) made the closed-loop bench churn connections."""
        query = select(MachineStateRow.state).where(MachineStateRow.machine == machine)
        with self._peek_slots:
            for attempt in (1, 2):
                with self._peek_guard:
                    connection = self._peek_connections.pop() if self._peek_connections else None
                if connection is None or connection.closed:
                    connection = self.engine.connect().execution_options(isolation_level="AUTOCOMMIT")
                try:
                    stored = connection.scalar(query)
                except DBAPIError as exc:
                    connection.close()
                    if attempt == 2 or not exc.connection_invalidated:
                        raise
                    continue
                except BaseException:
                    connection.close()
                    raise
                with self._peek_guard:
                    self._peek_connections.append(connection)
                return json.loads(stored) if stored else None
        raise AssertionError("unreachable")

    def _store(self, machine: str, state: State) -> None:
        """Write `state` as it is (after a guarded write rolled back: the backend's effect stays)."""
        self.transact(machine, lambda _old: (state, None))

    def ensure(self, machine: str) -> None:
        """Create the machine's row now, outside any write (a guarded write then only updates it)."""
        connection = self._connect()
        try:
            if connection.scalar(select(MachineStateRow.machine).where(MachineStateRow.machine == machine)) is None:
                connection.execute(insert(MachineStateRow).values(machine=machine, backend=self.backend, state=None,
                                                                  version=0))
            connection.commit()
        except IntegrityError:  # another process created it first
            connection.rollback()

    def close(self) -> None:
        if self._connection is not None:
            self._connection.close()
            self._connection = None
        with self._peek_guard:
            idle, self._peek_connections = self._peek_connections, []
        for connection in idle:
            connection.close()


def is_simulated(config: AnyMachineConfig) -> bool:
    return config.backend in ("fermi_sim", "fermi_twin")


def shared_store(config: AnyMachineConfig, engine: Engine, durable: bool = True) -> SqlStateStore | None:
    """The state store for a simulated machine (None for real adapters: their state is the machine's)."""
    if not is_simulated(config):
        return None
    store = SqlStateStore(engine, config.backend, durable)
    store.ensure(config.name)
    return store


def open_shared_machine(config: AnyMachineConfig, engine: Engine) -> SafeMachine:
    """The machine behind its safety layer, on the one shared state when it is simulated."""
    return open_machine(config, state_store=shared_store(config, engine))


@dataclass(frozen=True)
class Readout:
    """What a look at a machine shows: the actuators' read-back, one objective reading (None while the
    beam is off) and, when asked for, whether the beam is available."""

    raw: FloatArray
    reading: ObjectiveReading | None
    beam: bool | None


def _look(machine: Any, beam: bool) -> Readout:
    raw = np.asarray(machine.read_actuators(), dtype=np.float64)
    try:
        reading: ObjectiveReading | None = machine.read_objective()
    except BeamUnavailable:
        reading = None  # no beam, no reading: the caller says so instead of failing
    return Readout(raw=raw, reading=reading, beam=bool(machine.beam_available()) if beam else None)


_OBSERVERS: dict[tuple[str, str], tuple[AnyMachineConfig, Observer]] = {}
MAX_OBSERVERS = 32
_OBSERVERS_GUARD = threading.Lock()


def _observer(config: AnyMachineConfig, engine: Engine) -> Observer:
    """This process's observer of a simulated machine (one simulator built per machine and database, not
    per look; keyed by the database's URL, so a new engine on the same database reuses it)."""
    key = (engine.url.render_as_string(hide_password=False), config.name)
    with _OBSERVERS_GUARD:
        cached = _OBSERVERS.get(key)
        if cached is None or cached[0] != config:
            if cached is not None:
                _close_observer(_OBSERVERS.pop(key)[1])
            while len(_OBSERVERS) >= MAX_OBSERVERS:  # many databases in one process (tests): drop the oldest
                _close_observer(_OBSERVERS.pop(next(iter(_OBSERVERS)))[1])
            cached = (config, Observer(config.name, open_machine(config).inner, SqlStateStore(engine, config.backend)))
            _OBSERVERS[key] = cached
        return cached[1]


def _close_observer(observer: Observer) -> None:
    if isinstance(observer.store, SqlStateStore):
        observer.store.close()


def read_machine(config: AnyMachineConfig, engine: Engine, *, beam: bool = True) -> Readout:
    """Look at a machine without driving it. A real adapter (TANGO, EPICS) is read: its state is the
    machine's. A simulated one is observed (see the module's docstring): one SELECT, no write, no lock."""
    if is_simulated(config):
        return _observer(config, engine).look(lambda inner: _look(inner, beam))
    machine = open_machine(config)
    try:
        return _look(machine, beam)
    finally:
        machine.close()


def make_looking_env(config: AnyMachineConfig, engine: Engine) -> MachineEnv:
    """An env that only looks (advisory mode): on a simulator every read is a look (no lock, no write, its
    own noise) and a write is refused; a real machine is opened as for a run, which writes nothing unless
    asked to."""
    if not is_simulated(config):
        return make_env(config)
    return make_env(config, backend=ObservedMachine(_observer(config, engine)))


def make_shared_env(config: AnyMachineConfig, engine: Engine, durable: bool = True) -> MachineEnv:
    return make_env(config, state_store=shared_store(config, engine, durable))


# -- fault injection ---------------------------------------------------------------------------
class FaultRequest(BaseModel):
    """An explicit fault on a simulated machine: the beam knocked off for `events` writes or polls, or the
    machine put at a (seeded random, or given) setting from outside, as drift or a hand on a knob would."""

    kind: Literal["beam_loss", "setting"]
    events: int = Field(5, ge=1, le=10_000, description="beam_loss: writes or availability polls without beam")
    seed: int | None = Field(None, ge=0, le=2**31 - 1, description="setting: seeded uniform setting in the window")
    state: list[float] | None = Field(None, min_length=1, max_length=64,
                                      description="setting: this normalised setting in [0, 1] (instead of a seed)")


class NotSimulated(ValueError):
    """Faults are injected into simulated machines only; a real one has its own."""


def inject_fault(engine: Engine, config: AnyMachineConfig, fault: FaultRequest, who: str | None) -> dict[str, Any]:
    """Apply `fault` to the shared machine and write its audit row (event 'fault:<kind>')."""
    if not is_simulated(config):
        raise NotSimulated(f"machine '{config.name}' is not simulated ({config.backend}): faults are injected into "
                           "simulators only")
    store = SqlStateStore(engine, config.backend)
    try:
        shared = SharedMachine(config.name, open_machine(config).inner, store)
        window = config.window()
        if fault.kind == "beam_loss":
            if not hasattr(shared.inner, "inject_beam_loss"):
                raise NotSimulated(f"machine '{config.name}' ({config.backend}) has no beam to lose")
            shared.inject_beam_loss(fault.events)
            old = new = shared.setting
        else:
            if fault.state is not None:
                if len(fault.state) != len(config.reference) or not all(0 <= v <= 1 for v in fault.state):
                    raise ValueError(f"state must be {len(config.reference)} values in [0, 1]")
                target = np.asarray(fault.state, dtype=np.float64)
            else:
                target = np.random.default_rng(fault.seed).uniform(0.0, 1.0, size=len(config.reference))
            low, high = np.asarray(config.limits, dtype=np.float64).T
            old = shared.inject_setting(np.clip(window.to_raw(target), low, high))
            new = shared.setting
    finally:
        store.close()
    with engine.begin() as connection:
        connection.execute(insert(AuditEvent).values(
            time=utcnow(), machine=config.name, run_id=None, api_key_name=who, event=f"fault:{fault.kind}",
            old_raw=[float(v) for v in old], new_raw=[float(v) for v in new],
        ))
    return {"machine": config.name, "kind": fault.kind, "old_raw": [float(v) for v in old],
            "new_raw": [float(v) for v in new], "state": [float(v) for v in window.to_state(new)],
            "events": fault.events if fault.kind == "beam_loss" else None}
