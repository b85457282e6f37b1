"""One job drives a machine at a time: a leased lock.

With Redis (workers on any host) the lock is a key with a lease (PX) that the job's
heartbeat renews; a job whose worker dies loses the lock when the lease runs out. Which
run takes it next is not the lock's business: the machine's line in SQL decides which run
is claimed (service.runs.line), and the claimed run waits here only for the holder to let
go (a pre-empted training at its next step, a dead worker's lease). Without Redis
(embedded mode) the same contract holds inside one process.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import redis


class MachineLock(Protocol):
    def acquire(self, should_stop: Callable[[], bool]) -> None: ...
    def renew(self) -> bool: ...
    def release(self) -> None: ...


class RedisMachineLock:
    def __init__(self, client: redis.Redis, prefix: str, machine: str, run_id: int, lease_s: float) -> None:
        self.client, self.machine, self.run_id, self.lease_s = client, machine, run_id, lease_s
        self.lock = client.lock(f"{prefix}:machine-lock:{machine}", timeout=lease_s, thread_local=False)
        self.held = False

    def acquire(self, should_stop: Callable[[], bool], poll_s: float = 0.05) -> None:
        while True:
            if should_stop():
                raise InterruptedError("stopped while waiting for the machine")
            if self.lock.acquire(blocking=False):
                self.held = True
                return
            time.sleep(poll_s)

    def renew(self) -> bool:
        if not self.held:
            return True
        try:
            return bool(self.lock.extend(self.lease_s, replace_ttl=True))
        except redis.exceptions.LockError:
            return False

    def release(self) -> None:
        if self.held:
            self.held = False
            with contextlib.suppress(redis.exceptions.LockError):  # the lease ran out; someone else may hold it
                self.lock.release()


class _LocalLine:
    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.holder: int | None = None


_LOCAL: dict[str, _LocalLine] = {}
_LOCAL_GUARD = threading.Lock()


def _line(machine: str) -> _LocalLine:
    with _LOCAL_GUARD:
        return _LOCAL.setdefault(machine, _LocalLine())


class LocalMachineLock:
    """The embedded-mode lock: threads of one process."""

    def __init__(self, machine: str, run_id: int) -> None:
        self.line, self.run_id = _line(machine), run_id

    def acquire(self, should_stop: Callable[[], bool]) -> None:
        with self.line.condition:
            while self.line.holder is not None:
                if should_stop():
                    raise InterruptedError("stopped while waiting for the machine")
                self.line.condition.wait(0.05)
            self.line.holder = self.run_id

    def renew(self) -> bool:
        return True

    def release(self) -> None:
        with self.line.condition:
            if self.line.holder == self.run_id:
                self.line.holder = None
            self.line.condition.notify_all()


def redis_client(url: str, **kwargs: Any) -> redis.Redis:
    return redis.Redis.from_url(url, **kwargs)
