"""One simulated machine, however many processes open it.

A real machine has one state: every process that reads it sees the same setting. A simulator
built afresh per process would not (each API process and worker would start at the reference),
so a simulated backend that can `snapshot()` and `restore()` its whole state (setting, drift,
faults, random streams) is opened through `SharedMachine`: every call restores the stored
state, runs, and stores the result, inside one `StateStore.transact`, which serialises the
processes (the service's store is a row in SQL, service.machine_state). Real adapters need none
of this; their state lives in the machine.

`reseed` on a shared machine restarts only its random streams: seeding must not teleport a
machine that other processes see (`inject_setting` is the explicit, audited way to move it).
What a simulator keeps per opener (a read-back taken too soon after one's own write is stale;
another process, or a later run, reads a settled one) stays out of the snapshot.

A look that is not a run's step (`GET /machines/{name}/state`, the live view's sampler, advisory mode
through `ObservedMachine`) goes through `Observer` instead: one read of the stored state
(`StateStore.peek`: no lock, no write), the calls on a private copy, and the copy thrown away. Such a
look must not move the machine a run is driving, so it does not consume the shared random streams: it
draws its noise from a stream of its own (fresh entropy), the same sensor read once more. Consuming
the shared stream would make a seeded run's readings depend on how many pages watched it; peeking at
it without consuming would show every viewer the very noise the run's next reading gets, and the same
number on every look until the run moves. Nor does a look count as time passing (a beam loss counts
down with a run's writes and polls, the simulated clock of machine_interface.drift with a run's writes
and readings and `advance_clock`), use up a fault injected for a run's next calls (`_RUN_FAULTS`), or
change what a simulator remembers of its last reading (the frozen sensor, the twin's reset ramp).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import astuple
from typing import Any, ClassVar, Protocol, TypeVar, runtime_checkable

import numpy as np

from machine_interface.protocol import ActuatorSpec, FloatArray, ObjectiveReading

T = TypeVar("T")
State = dict[str, Any]


@runtime_checkable
class Snapshottable(Protocol):
    """A simulated backend whose whole state is plain data (JSON after `encode`)."""

    def snapshot(self) -> State: ...

    def restore(self, state: State) -> None: ...

    def reseed_noise(self, seed: int | None) -> None: ...


class StateStore(Protocol):
    """Where shared machine states live; `transact` runs `body` on the stored state (None: never stored)
    with every other process's `transact` of the same machine waiting, and stores what it returns;
    `peek` returns the stored state as it is, waiting for no one and writing nothing."""

    def transact(self, machine: str, body: Callable[[State | None], tuple[State, T]]) -> T: ...

    def peek(self, machine: str) -> State | None: ...


def encode(value: Any) -> Any:
    """numpy arrays, readings and generators as JSON-able values (see `decode`)."""
    if isinstance(value, np.ndarray):
        return {"__array__": value.tolist()}
    if isinstance(value, ObjectiveReading):
        return {"__reading__": list(astuple(value))}
    if isinstance(value, np.random.Generator):
        return {"__rng__": value.bit_generator.state}
    if isinstance(value, np.generic):
        return value.item()
    return value


def decode(value: Any) -> Any:
    if isinstance(value, dict) and "__array__" in value:
        return np.asarray(value["__array__"], dtype=np.float64)
    if isinstance(value, dict) and "__reading__" in value:
        v, shots, true = value["__reading__"]
        return ObjectiveReading(value=v, shots=tuple(shots), true_value=true)
    if isinstance(value, dict) and "__rng__" in value:
        rng = np.random.default_rng()
        rng.bit_generator.state = value["__rng__"]
        return rng
    return value


def snapshot_fields(obj: object, names: tuple[str, ...]) -> State:
    return {name: encode(getattr(obj, name)) for name in names}


def restore_fields(obj: object, state: State) -> None:
    for name, value in state.items():
        setattr(obj, name, decode(value))


class SharedState:
    """What a simulator shares across processes: the attributes it names in `_STATE` (its options
    stay in the config); `_rng` holds its random processes."""

    _STATE: tuple[str, ...] = ()
    _RUN_FAULTS: tuple[str, ...] = ()  # counted faults injected for a run's next calls (an observer skips them)
    _rng: np.random.Generator

    def snapshot(self) -> State:
        """Everything that changes while the machine runs, as JSON-able data."""
        return snapshot_fields(self, self._STATE)

    def restore(self, state: State) -> None:
        restore_fields(self, state)

    def reseed_noise(self, seed: int | None) -> None:
        """Restart the random processes only; setting, drift and pending faults stay."""
        self._rng = np.random.default_rng(seed)

    def observe(self, state: State) -> None:
        """Become a private copy of `state` for a look that is never stored (see the module's docstring):
        its own random stream, and none of the faults injected for a run's next calls."""
        self.restore(state)
        for name in self._RUN_FAULTS:
            setattr(self, name, 0)
        self._rng = np.random.default_rng()


class SharedMachine:
    """A `Machine` whose state lives in a `StateStore`: every process sees one machine."""

    reseed_moves: ClassVar[bool] = False  # SafeMachine keeps its last command across a reseed

    def __init__(self, name: str, inner: Any, store: StateStore) -> None:
        if not isinstance(inner, Snapshottable):
            raise TypeError(f"{type(inner).__name__} cannot share its state (no snapshot/restore)")
        self.name, self.store = name, store
        self.inner: Any = inner  # a simulator: the extras below are its own (setting, faults)

    def _do(self, call: Callable[[], T]) -> T:
        """Run `call` on the stored state and store the state it leaves, errors included (an injected
        fault that fired is used up, whatever the caller does with the exception)."""

        def body(state: State | None) -> tuple[State, tuple[bool, Any]]:
            if state is not None:
                self.inner.restore(state)
            try:
                outcome: tuple[bool, Any] = (True, call())
            except Exception as exc:
                outcome = (False, exc)
            return self.inner.snapshot(), outcome

        ok, value = self.store.transact(self.name, body)
        if not ok:
            raise value
        result: T = value
        return result

    # the Machine protocol
    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        specs: tuple[ActuatorSpec, ...] = self.inner.actuators
        return specs

    def read_actuators(self) -> FloatArray:
        return self._do(self.inner.read_actuators)

    def write_actuators(self, values: FloatArray) -> None:
        self._do(lambda: self.inner.write_actuators(values))

    def read_objective(self) -> ObjectiveReading:
        return self._do(self.inner.read_objective)

    def beam_available(self) -> bool:
        return self._do(self.inner.beam_available)

    def close(self) -> None:
        """Close the backend and the store's connection (a store reopens it if the machine is used again):
        a job in a long-lived process (embedded mode, a shift of hundreds of runs) must not leave one
        connection per run to the garbage collector, which exhausts the pool."""
        self.inner.close()
        close = getattr(self.store, "close", None)
        if callable(close):
            close()

    # simulator extras, on the shared state
    def reseed(self, seed: int | None) -> None:
        """Restart the random streams only: the setting, drift and faults stay where they are."""
        self._do(lambda: self.inner.reseed_noise(seed))

    def inject_beam_loss(self, events: int) -> None:
        self._do(lambda: self.inner.inject_beam_loss(events))

    def inject_setting(self, values: FloatArray) -> FloatArray:
        """Put the machine at `values` (raw) from outside, as drift or a hand on a knob would; returns
        where it was. The caller audits it: this is a fault injection, not a write of a run."""
        def move() -> FloatArray:
            old: FloatArray = self.inner.setting
            self.inner.inject_setting(values)
            return old

        return self._do(move)

    @property
    def setting(self) -> FloatArray:
        value: FloatArray = self._do(lambda: self.inner.setting)
        return value

    def true_intensity(self, raw: FloatArray | None = None) -> float:
        value: float = self._do(lambda: self.inner.true_intensity(raw))
        return value

    def advance_clock(self, seconds: float) -> None:
        """Idle time on the shared simulated clock (machine_interface.drift): every opener sees it."""
        self._do(lambda: self.inner.advance_clock(seconds))

    @property
    def clock_s(self) -> float:
        """The shared simulated clock, seconds since the machine's reseed."""
        value: float = self._do(lambda: self.inner.clock_s)
        return value


class Observer:
    """Looks at a shared machine that change nothing: each `look` peeks at the stored state (no lock, no
    write: it neither waits for a run's step nor makes one wait), runs `call` on a private copy of the
    simulator and forgets the copy (see the module's docstring for what a look does not consume).
    Thread-safe; one per machine and process is enough."""

    def __init__(self, name: str, inner: Any, store: StateStore) -> None:
        if not isinstance(inner, Snapshottable):
            raise TypeError(f"{type(inner).__name__} cannot share its state (no snapshot/restore)")
        self.name, self.store = name, store
        self.inner: Any = inner  # a simulator: a private copy, restored from the store on every look
        self._initial = inner.snapshot()  # what a machine never stored is: a fresh simulator
        self._guard = threading.Lock()

    def look(self, call: Callable[[Any], T]) -> T:
        stored = self.store.peek(self.name)
        state = self._initial if stored is None else stored
        with self._guard:
            observe = getattr(self.inner, "observe", None)
            if callable(observe):  # SharedState.observe
                observe(state)
            else:  # a Snapshottable of its own making: the state, with random streams of the look's own
                self.inner.restore(state)
                self.inner.reseed_noise(None)
            return call(self.inner)


class ObservedMachine:
    """A read-only `Machine` on an `Observer`: every read is a look (nothing stored, no lock, its own
    noise); a write is refused. For what only looks: advisory mode asks a policy what it would do."""

    reseed_moves: ClassVar[bool] = False

    def __init__(self, observer: Observer) -> None:
        self.observer = observer

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        specs: tuple[ActuatorSpec, ...] = self.observer.inner.actuators
        return specs

    def read_actuators(self) -> FloatArray:
        return self.observer.look(lambda inner: np.asarray(inner.read_actuators(), dtype=np.float64))

    def read_objective(self) -> ObjectiveReading:
        reading: ObjectiveReading = self.observer.look(lambda inner: inner.read_objective())
        return reading

    def beam_available(self) -> bool:
        return bool(self.observer.look(lambda inner: inner.beam_available()))

    def write_actuators(self, values: FloatArray) -> None:
        raise PermissionError(f"machine '{self.observer.name}' is open for looking only: no write")

    def reseed(self, seed: int | None) -> None:
        """A look has its own noise already: nothing to seed, nothing shared to restart."""

    def close(self) -> None:
        """Nothing to release (the observer's connection is its process's)."""
