"""One job drives a machine at a time: a leased lock with a first-come-first-served queue.

With Redis (workers on any host) the lock is a key with a lease (PX) that the job's
heartbeat renews; a job whose worker dies loses the lock when the lease runs out. Waiters
queue in a sorted set scored by run id, so machine jobs run in the order they were
created. Without Redis (embedded mode) the same contract holds inside one process.
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any, Protocol

import redis


class MachineLock(Protocol):
    def acquire(self, should_stop: Callable[[], bool], is_stale: Callable[[int], bool]) -> None: ...
    def renew(self) -> bool: ...
    def release(self) -> None: ...


class RedisMachineLock:
    def __init__(self, client: redis.Redis, prefix: str, machine: str, run_id: int, lease_s: float) -> None:
        self.client, self.machine, self.run_id, self.lease_s = client, machine, run_id, lease_s
        self.queue_key = f"{prefix}:machine-queue:{machine}"
        self.lock = client.lock(f"{prefix}:machine-lock:{machine}", timeout=lease_s, thread_local=False)
        self.held = False

    def acquire(self, should_stop: Callable[[], bool], is_stale: Callable[[int], bool], poll_s: float = 0.05) -> None:
        """Wait in line; `is_stale(run_id)` lets a waiter drop runs that ended without leaving the line."""
        self.client.zadd(self.queue_key, {str(self.run_id): self.run_id}, nx=True)
        try:
            while True:
                if should_stop():
                    raise InterruptedError("stopped while waiting for the machine")
                head: list[bytes] = self.client.zrange(self.queue_key, 0, 0)  # type: ignore[assignment]
                head_id = int(head[0]) if head else self.run_id
                if head_id == self.run_id:
                    if self.lock.acquire(blocking=False):
                        self.held = True
                        return
                elif is_stale(head_id):
                    self.client.zrem(self.queue_key, str(head_id))
                    continue
                time.sleep(poll_s)
        finally:
            self.client.zrem(self.queue_key, str(self.run_id))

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


def machine_busy_redis(client: redis.Redis, prefix: str, machine: str) -> bool:
    return bool(client.exists(f"{prefix}:machine-lock:{machine}") or client.zcard(f"{prefix}:machine-queue:{machine}"))


class _LocalLine:
    def __init__(self) -> None:
        self.condition = threading.Condition()
        self.waiting: list[int] = []
        self.holder: int | None = None


_LOCAL: dict[str, _LocalLine] = {}
_LOCAL_GUARD = threading.Lock()


def _line(machine: str) -> _LocalLine:
    with _LOCAL_GUARD:
        return _LOCAL.setdefault(machine, _LocalLine())


class LocalMachineLock:
    """The embedded-mode lock: threads of one process, same first-come-first-served order."""

    def __init__(self, machine: str, run_id: int) -> None:
        self.line, self.run_id = _line(machine), run_id

    def acquire(self, should_stop: Callable[[], bool], is_stale: Callable[[int], bool]) -> None:
        with self.line.condition:
            self.line.waiting.append(self.run_id)
            self.line.waiting.sort()
            try:
                while not (self.line.holder is None and self.line.waiting[0] == self.run_id):
                    if should_stop():
                        raise InterruptedError("stopped while waiting for the machine")
                    self.line.condition.wait(0.05)
                self.line.holder = self.run_id
            finally:
                self.line.waiting.remove(self.run_id)
                self.line.condition.notify_all()

    def renew(self) -> bool:
        return True

    def release(self) -> None:
        with self.line.condition:
            if self.line.holder == self.run_id:
                self.line.holder = None
            self.line.condition.notify_all()


def machine_busy_local(machine: str) -> bool:
    line = _line(machine)
    with line.condition:
        return line.holder is not None or bool(line.waiting)


def redis_client(url: str, **kwargs: Any) -> redis.Redis:
    return redis.Redis.from_url(url, **kwargs)
