"""The answers of the two GETs a control room polls (a run's status, a machine's state), shared by the
requests of one API process for up to `Settings.poll_cache_s`.

Twenty screens polling one run ask the same question twenty times a second; one database read (and
one serialisation) answers all of them within that window, on the event loop, without a thread-pool
hop: profiled under the API bench's load, the two routes' ORM reads, serialisation and thread hand-offs
were most of the API's CPU at 200 req/s (benchmarks/decisions/030-api-first-cuts-under-load.md; the
sharing's figures: benchmarks/decisions/033-polled-answers-shared.md). An answer is at most
`poll_cache_s` old (default 0.25 s, below the page's 1 s poll); this process's own writes to a run or a
machine (cancel, resume, a correction it waited for, a fault) drop the entry once they are committed, so a
caller that changed something and asks again sees the change. A read that began before that drop cannot
put its older answer back (`put`'s `read_at`): concurrent pollers would otherwise hide one's own cancel.
0 turns the sharing off.
"""

from __future__ import annotations

import time
from collections.abc import Hashable


class PolledViews:
    """Serialised answers by key (`("run", 12)`, `("machine", "fermi-sim")`), each good for `ttl_s`."""

    def __init__(self, ttl_s: float, max_entries: int = 4096) -> None:
        self.ttl_s, self.max_entries = ttl_s, max_entries
        self._entries: dict[Hashable, tuple[bytes, float]] = {}
        self._forgotten: dict[Hashable, float] = {}  # when each key was last dropped (monotonic)

    def get(self, key: Hashable) -> bytes | None:
        entry = self._entries.get(key)
        if entry is None or entry[1] <= time.monotonic():
            return None
        return entry[0]

    def put(self, key: Hashable, body: bytes, read_at: float | None = None) -> None:
        """Keep `body` for `ttl_s`, unless the read that made it began (`read_at`, monotonic) before the
        key was last dropped: that answer may predate a write this process committed."""
        if self.ttl_s <= 0:
            return
        dropped = self._forgotten.get(key)
        if dropped is not None and (read_at is None or read_at <= dropped):
            return
        if len(self._entries) >= self.max_entries:  # bounded: drop what has expired, else everything
            now = time.monotonic()
            self._entries = {k: v for k, v in self._entries.items() if v[1] > now}
            if len(self._entries) >= self.max_entries:
                self._entries.clear()
        self._entries[key] = (body, time.monotonic() + self.ttl_s)

    def forget(self, key: Hashable) -> None:
        now = time.monotonic()
        self._entries.pop(key, None)
        if len(self._forgotten) >= self.max_entries:  # a drop older than a read in flight can be let go
            self._forgotten = {k: t for k, t in self._forgotten.items() if t > now - 60.0}
        self._forgotten[key] = now
