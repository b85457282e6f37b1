"""The transaction a machine write runs in, for whatever the backend must store with it.

`SqlWriteGuard` (service.fencing) holds one transaction across each actuator write: the token check,
the backend write and the audit row. A simulated backend whose state is in the same database
(service.machine_state) writes that state in this transaction too, so the state and the audit row
commit together; writing it on another connection would wait for the guard's own lock on SQLite.
If the guard rolls back (the backend refused the write, or the audit insert failed after it), the
`after_rollback` callbacks store what the backend did anyway: a fault that fired stays used up.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from sqlalchemy import Connection


@dataclass
class Ambient:
    connection: Connection
    after_rollback: list[Callable[[], None]] = field(default_factory=list)


_LOCAL = threading.local()


@contextlib.contextmanager
def within(ambient: Ambient) -> Iterator[Ambient]:
    """Make `ambient` this thread's write transaction for the duration of the block."""
    previous = getattr(_LOCAL, "ambient", None)
    _LOCAL.ambient = ambient
    try:
        yield ambient
    finally:
        _LOCAL.ambient = previous


def current() -> Ambient | None:
    ambient: Ambient | None = getattr(_LOCAL, "ambient", None)
    return ambient
