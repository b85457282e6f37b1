"""Background loops that outlive any error of a tick: the scheduler, the API's reaper, the live samplers.

A tick that raises is logged as one line (the exception's type and first line), with the traceback once
per exception type in the loop's life (then at debug), and the loop waits a capped exponential back-off
before the next tick (1 s doubling to 30 s by default, never shorter than the loop's interval), reset by a
good tick. A database outage, a Redis restart or a bad row then costs the loop some ticks, never the loop:
before, the scheduler's process ended at the first error, and its reaper and reconciler with it.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable

FIRST_BACKOFF_S = 1.0
MAX_BACKOFF_S = 30.0


def one_line(exc: BaseException) -> str:
    """`Type: first line of the message`: what a log line or a status field shows of an error."""
    text = str(exc).strip()
    first = text.splitlines()[0] if text else ""
    return f"{type(exc).__name__}: {first}" if first else type(exc).__name__


class TickGuard:
    """One loop's ticks: runs each, counts the failures in a row, logs them and says how long to wait."""

    def __init__(self, name: str, log: logging.Logger, first_backoff_s: float = FIRST_BACKOFF_S,
                 max_backoff_s: float = MAX_BACKOFF_S) -> None:
        self.name, self.log = name, log
        self.first_backoff_s, self.max_backoff_s = first_backoff_s, max_backoff_s
        self.failures = 0  # in a row; 0 after a good tick
        self.last_error: str | None = None  # the latest failure, kept after recovery for a status page
        self.last_ok: float | None = None  # epoch seconds of the last good tick
        self.ticks = 0
        self._traced: set[type[BaseException]] = set()

    def run(self, tick: Callable[[], object]) -> bool:
        """One tick; False (logged) if it raised. Only Exception is caught: KeyboardInterrupt still ends it."""
        self.ticks += 1
        try:
            tick()
        except Exception as exc:
            self.failures += 1
            self.last_error = one_line(exc)
            first_of_kind = type(exc) not in self._traced
            self._traced.add(type(exc))
            self.log.warning("%s: tick failed (%s); backing off %g s (%d in a row)", self.name, self.last_error,
                             self.backoff_s(), self.failures, exc_info=first_of_kind)
            if not first_of_kind:
                self.log.debug("%s: traceback of the failed tick", self.name, exc_info=True)
            return False
        if self.failures:
            self.log.warning("%s: ticks good again after %d failed (last: %s)", self.name, self.failures,
                             self.last_error)
        self.failures = 0
        self.last_ok = time.time()
        return True

    def backoff_s(self) -> float:
        """The wait after the current run of failures (0 when there is none)."""
        if not self.failures:
            return 0.0
        return min(self.max_backoff_s, self.first_backoff_s * 2 ** (self.failures - 1))

    def delay(self, interval_s: float) -> float:
        """The wait before the next tick: the interval, or the back-off if that is longer."""
        return max(interval_s, self.backoff_s())


def run_every(guard: TickGuard, tick: Callable[[], object], interval_s: float, stop: threading.Event,
              after: Callable[[bool], object] | None = None) -> None:
    """Tick until `stop` is set, whatever the ticks raise; `after(ok)` follows each tick (a heartbeat) and is
    guarded the same way, so a failing heartbeat does not end the loop either."""
    while not stop.is_set():
        ok = guard.run(tick)
        if after is not None:
            try:
                after(ok)
            except Exception as exc:
                guard.log.warning("%s: after the tick: %s", guard.name, one_line(exc))
        stop.wait(guard.delay(interval_s))
