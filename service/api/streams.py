"""Server-sent event streams: a bounded number of them, none holding a database connection between updates.

Each open stream costs a short database read per tick and nothing in between: the stream sleeps on
the event loop (no thread), and its reads run on a few threads of their own, so viewers cannot crowd
out the threads and connections the other routes need (45 streams made `/health` take 6.5 s; 150
exhausted the connection pool). Beyond a cap per API key, and one for the whole process, a new
stream is refused with 429 and a message that says which cap; the last few of the process's slots are
kept for operators and admins.
"""

from __future__ import annotations

import threading
from collections.abc import AsyncIterator, Callable
from typing import Any

import anyio
from fastapi import HTTPException
from fastapi.responses import StreamingResponse
from starlette.types import Receive, Scope, Send

READ_THREADS = 4  # concurrent database reads of all streams together


class StreamSlots:
    """Open streams per key and in all; a slot is taken before a stream starts and given back when it ends."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self.open: dict[str, int] = {}
        self.viewers = 0  # of the open streams, the viewers'
        self._reads: anyio.CapacityLimiter | None = None

    @property
    def total(self) -> int:
        return sum(self.open.values())

    def take(self, key: str, per_key: int, total: int, reserve: int = 0, viewer: bool = False) -> None:
        """Take a slot for `key`, or raise the 429 that names the cap reached. The last `reserve` slots of
        `total` are an operator's: viewers' dashboards must not lock the control room out of its live view."""
        with self._lock:
            mine = self.open.get(key, 0)
            if mine >= per_key:
                raise HTTPException(429, headers={"Retry-After": "5"}, detail=(
                    f"key '{key}' has {mine} live event streams open, the most one key may have "
                    f"(BEAMTUNE_MAX_STREAMS_PER_KEY={per_key}): close one, or poll GET /api/v1/runs/{{id}}"))
            if viewer and self.viewers >= total - reserve:
                raise HTTPException(429, headers={"Retry-After": "5"}, detail=(
                    f"viewers have {self.viewers} live event streams open, the most this server gives viewers "
                    f"(BEAMTUNE_MAX_STREAMS={total} less BEAMTUNE_OPERATOR_STREAMS={reserve} kept for operators): "
                    "try again later, or poll GET /api/v1/runs/{id}"))
            if self.total >= total:
                raise HTTPException(429, headers={"Retry-After": "5"}, detail=(
                    f"{self.total} live event streams are open, the most this server takes "
                    f"(BEAMTUNE_MAX_STREAMS={total}): try again later, or poll GET /api/v1/runs/{{id}}"))
            self.open[key] = mine + 1
            self.viewers += viewer

    def give_back(self, key: str, viewer: bool = False) -> None:
        with self._lock:
            self.viewers -= viewer
            left = self.open.get(key, 0) - 1
            if left > 0:
                self.open[key] = left
            else:
                self.open.pop(key, None)

    @property
    def reads(self) -> anyio.CapacityLimiter:
        """The threads the streams' reads share (made on first use, inside the event loop)."""
        if self._reads is None:
            self._reads = anyio.CapacityLimiter(READ_THREADS)
        return self._reads

    async def read(self, function: Callable[[], Any]) -> Any:
        return await anyio.to_thread.run_sync(function, limiter=self.reads)


class SlotStream(StreamingResponse):
    """A streaming response that gives its slot back however it ends: done, client gone, or cancelled."""

    def __init__(self, content: AsyncIterator[str], release: Callable[[], None], **kwargs: Any) -> None:
        super().__init__(content, **kwargs)
        self._release: Callable[[], None] | None = release

    def release(self) -> None:
        if self._release is not None:
            release, self._release = self._release, None
            release()

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        try:
            await super().__call__(scope, receive, send)
        finally:
            self.release()
