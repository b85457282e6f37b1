"""A run's live feed: one database read per tick for all the event streams of that run in this process.

A stream reading the run, its new points and its episodes on a session of its own every tick made,
with 20 viewers of one training, 40 reads a second (4 queries each) of the same rows, and serialised
the same `run` event 40 times (benchmarks/decisions/032-event-streams-share-reads.md). So the streams
of one run (and one interval) in an API process share a `RunFeed`:
- the feed has no task or thread of its own: when a stream's tick is due and the feed's newest
  read is older than the interval, that stream reads for all (the others that are due wait for the
  same read); a stream that joins in between is answered from the newest read;
- a read is incremental: the transitions after the last id read, and the episodes from the first
  one still open (an episode row changes only while open: service.store.recording), not the whole
  table; the episode table is rebuilt in memory from the rows kept;
- what is sent is serialised once per read and shared by the streams (`run`, `episodes`, and the
  `points` of streams that are at the same place, which all but a newcomer are).

Each stream keeps its own place (points sent, episodes seen), so its events are what one stream
reading alone sent: `run` every tick, `points` when there are new ones (a newcomer gets all of
them), `episodes` when their count, longest length, last id or number ended changed (a newcomer gets the
table), `end` when the run ended or is gone. (The number ended counts: without it the table was not
sent again when the last episode ended, and a stream's last table showed it unfinished.)

Not skipped: a tick whose rows did not change still costs its read (three SELECTs): the run row
has no stamp that moves with the writes (its heartbeat and progress are written by a thread of
their own, every few seconds, apart from the transitions).
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
from collections.abc import AsyncIterator, Awaitable, Callable
from dataclasses import dataclass, field
from typing import Any

import anyio
from sqlalchemy import select
from sqlalchemy.orm import Session, sessionmaker

from service.db.models import FINISHED_STATUSES, Episode, Run
from service.runs import series
from service.runs.series import EPISODE_COLUMNS
from service.runs.view import run_out


def sse(event: str, data: Any) -> str:
    return f"event: {event}\ndata: {json.dumps(data, default=str)}\n\n"


@dataclass(frozen=True)
class Snapshot:
    """One read of a run: what every stream of it sends from, until the next read."""

    seq: int
    at: float  # time.monotonic() when the read began
    run_event: str | None  # None: the run is gone
    status: str | None
    n_points: int  # the feed's first n_points points are this read's
    episode_rows: tuple[Any, ...]  # the run's episodes as rows of EPISODE_COLUMNS
    episodes_stamp: tuple[Any, ...]  # (count, longest length, last id, ended): what the streams compare
    _episodes_event: list[str] = field(default_factory=list, compare=False, repr=False)

    @property
    def finished(self) -> bool:
        return self.run_event is None or self.status in FINISHED_STATUSES

    def episodes_event(self) -> str:
        if not self._episodes_event:  # serialised on first use, once for all the streams
            self._episodes_event.append(sse("episodes", series.episode_table(self.episode_rows)))
        return self._episodes_event[0]


class RunReader:
    """The incremental reads of one run (in a worker thread, one at a time), on a session opened and
    closed within each read: no connection is held between ticks."""

    def __init__(self, sessions: sessionmaker[Session], run_id: int) -> None:
        self.sessions, self.run_id = sessions, run_id
        self.points: list[dict[str, Any]] = []  # every point read so far, in order (append only)
        self.last_id = 0
        self.episode_rows: list[Any] = []  # rows of EPISODE_COLUMNS, in order
        self.seq = 0

    def read(self) -> Snapshot:
        started = time.monotonic()
        run_id = self.run_id
        with self.sessions() as session:
            run = session.get(Run, run_id)
            if run is None:
                self.seq += 1
                return Snapshot(self.seq, started, None, None, len(self.points), (), ())
            out = run_out(session, run).model_dump(mode="json")
            new = series.points(session, run_id, self.last_id, len(self.points))
            # the rows up to the first open episode are final; from there on they are read again
            keep = next((i for i, row in enumerate(self.episode_rows) if row.ended_at is None), len(self.episode_rows))
            after = self.episode_rows[keep - 1].id if keep else 0
            tail = session.execute(select(*EPISODE_COLUMNS).where(Episode.run_id == run_id, Episode.id > after)
                                   .order_by(Episode.id)).all()
        self.points.extend(new)
        if new:
            self.last_id = new[-1]["id"]
        self.episode_rows[keep:] = tail
        rows = tuple(self.episode_rows)
        stamp = (len(rows), max((r.length for r in rows), default=None), rows[-1].id if rows else None,
                 sum(r.ended_at is not None for r in rows))
        self.seq += 1
        return Snapshot(self.seq, started, sse("run", out), out["status"], len(self.points), rows, stamp)


class RunFeed:
    """The shared reads of one run at one interval, for the streams of one event loop."""

    def __init__(self, reader: RunReader, interval: float,
                 run_read: Callable[[Callable[[], Snapshot]], Awaitable[Snapshot]]) -> None:
        self.reader, self.interval, self._run_read = reader, interval, run_read
        self.snapshot: Snapshot | None = None
        self.reads = 0  # database reads made (for tests and metrics)
        self.subscribers = 0
        self._reading: anyio.Event | None = None
        self._points_events: dict[tuple[int, int], str] = {}  # (from, to) -> event, for the newest read

    async def newer_than(self, seq: int) -> Snapshot:
        """A read after `seq` no older than the interval: the newest if it is, else a new one (made by
        this caller, or awaited if another is making it)."""
        while True:
            snap = self.snapshot
            if snap is not None and snap.seq > seq and time.monotonic() - snap.at < self.interval:
                return snap
            if self._reading is not None:
                await self._reading.wait()
                if self.snapshot is not None and self.snapshot.seq > seq:
                    return self.snapshot  # the read this caller waited for (a failed one: read again)
                continue
            done = self._reading = anyio.Event()
            try:
                # shielded: a reader whose viewer leaves still finishes the read the others wait for
                with anyio.CancelScope(shield=True):
                    self.reads += 1
                    fresh = self.snapshot = await self._run_read(self.reader.read)
                    self._points_events = {}
            finally:
                self._reading = None
                done.set()
            return fresh

    def points_event(self, start: int, stop: int) -> str:
        key = (start, stop)
        event = self._points_events.get(key)
        if event is None:
            event = self._points_events[key] = sse("points", self.reader.points[start:stop])
        return event


class RunFeeds:
    """The feeds of this process, by event loop, run and interval; a feed lives while a stream follows it."""

    def __init__(self) -> None:
        self._feeds: dict[tuple[int, int, float], RunFeed] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._feeds)

    def feed(self, key: tuple[int, int, float]) -> RunFeed | None:
        return self._feeds.get(key)

    async def follow(self, sessions: sessionmaker[Session], run_id: int, interval: float,
                     run_read: Callable[[Callable[[], Snapshot]], Awaitable[Snapshot]]) -> AsyncIterator[list[str]]:
        """The events of each tick of one stream of `run_id`; the last list ends with `end`."""
        key = (id(asyncio.get_running_loop()), run_id, interval)
        with self._lock:
            feed = self._feeds.get(key)
            if feed is None:
                feed = self._feeds[key] = RunFeed(RunReader(sessions, run_id), interval, run_read)
            feed.subscribers += 1
        try:
            seq, sent, stamp = 0, 0, None
            while True:
                snap = await feed.newer_than(seq)
                seq = snap.seq
                if snap.run_event is None:
                    yield [sse("end", {"status": "deleted"})]
                    return
                events = [snap.run_event]
                if snap.n_points > sent:
                    events.append(feed.points_event(sent, snap.n_points))
                    sent = snap.n_points
                if snap.episodes_stamp != stamp:
                    events.append(snap.episodes_event())
                    stamp = snap.episodes_stamp
                if snap.finished:
                    events.append(sse("end", {"status": snap.status}))
                    yield events
                    return
                yield events
                await anyio.sleep(max(0.0, snap.at + feed.interval - time.monotonic()))
        finally:
            with self._lock:
                feed.subscribers -= 1
                if feed.subscribers == 0 and self._feeds.get(key) is feed:
                    del self._feeds[key]
