"""The event streams of one run share its reads (service.api.run_feeds).

Before: each `GET /runs/{id}/events` stream read the run, its new points and its episodes on its own
every tick, so N viewers of a training cost N reads of the same rows per tick. Here N streams of one
run, followed at once, cost one read per tick, and each still gets what a stream alone got: every
point once and in order (a late joiner all of them in its first `points`), the episode table, `end`.
"""

from __future__ import annotations

import json
import re
import threading
import time
from typing import Any

import anyio
from sqlalchemy import event, insert, update

from service.api.deps import AppState
from service.api.routers.live import event_stream
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Episode, Run, TransitionRow, utcnow
from service.settings import Settings

STREAMS, INTERVAL = 10, 0.2


def _parse(chunks: list[str]) -> list[tuple[str, Any]]:
    out = []
    for chunk in chunks:
        name, data = chunk.strip().split("\n")
        out.append((name.removeprefix("event: "), json.loads(data.removeprefix("data: "))))
    return out


class Writer:
    """A run that records a step now and then in its own connection, as a job's recorder does."""

    def __init__(self, url: str) -> None:
        self.engine = make_engine(url)
        with self.engine.begin() as c:
            self.run_id = c.execute(insert(Run).values(
                kind="correct", machine="fermi-sim", algorithm="cobyla", budget=10, status="running",
                started_at=utcnow(), heartbeat_at=utcnow(), params={}, options={}, progress={}, metrics={},
                attempts=0)).inserted_primary_key[0]
        self.episode_id: int | None = None
        self.steps = 0

    def new_episode(self) -> None:
        with self.engine.begin() as c:
            if self.episode_id is not None:
                c.execute(update(Episode).where(Episode.id == self.episode_id).values(ended_at=utcnow()))
            self.episode_id = c.execute(insert(Episode).values(
                run_id=self.run_id, index=0 if self.episode_id is None else 1, length=0, initial_intensity=0.5,
                final_intensity=0.5, success=False, started_at=utcnow())).inserted_primary_key[0]
            self.length = 0

    def step(self) -> None:
        self.steps += 1
        self.length += 1
        with self.engine.begin() as c:
            c.execute(insert(TransitionRow), [{
                "run_id": self.run_id, "episode_id": self.episode_id, "machine": "fermi-sim", "step": self.length - 1,
                "obs": b"", "action": b"", "reward": 0.0, "next_obs": b"", "terminated": False, "truncated": False,
                "raw_actuators": b"", "intensity": self.steps / 100, "source": "real", "time": utcnow()}])
            c.execute(update(Episode).where(Episode.id == self.episode_id).values(
                length=self.length, final_intensity=self.steps / 100))

    def finish(self) -> None:
        with self.engine.begin() as c:
            c.execute(update(Episode).where(Episode.id == self.episode_id).values(ended_at=utcnow(), success=True))
            c.execute(update(Run).where(Run.id == self.run_id).values(status="succeeded", finished_at=utcnow()))


def test_streams_of_one_run_make_one_read_per_tick_and_each_gets_every_point(db_url: str) -> None:
    writer = Writer(db_url)
    writer.new_episode()
    for _ in range(3):
        writer.step()
    engine = make_engine(db_url)
    run_reads: list[str] = []

    @event.listens_for(engine, "before_cursor_execute")
    def count(conn: Any, cursor: Any, statement: str, *args: Any) -> None:
        if re.search(r"FROM runs\s+WHERE runs.id = \S+\s*$", statement):  # the run row by its id
            run_reads.append(statement)

    state = AppState(settings=Settings(database_url=db_url), engine=engine, sessions=make_sessionmaker(engine),
                     dispatcher=None)  # type: ignore[arg-type]  # the streams use no dispatcher
    got: dict[int, list[str]] = {}

    async def follow(i: int) -> None:
        got[i] = [chunk async for chunk in event_stream(state, writer.run_id, INTERVAL)]

    def write_meanwhile() -> None:
        for _ in range(4):
            time.sleep(0.3)
            writer.step()
        writer.new_episode()
        for _ in range(3):
            time.sleep(0.3)
            writer.step()
        time.sleep(0.3)
        writer.finish()

    async def main() -> None:
        async with anyio.create_task_group() as tg:
            for i in range(STREAMS - 1):
                tg.start_soon(follow, i)
            thread = threading.Thread(target=write_meanwhile)
            thread.start()
            await anyio.sleep(1.0)  # a viewer that comes late, after points were written
            tg.start_soon(follow, STREAMS - 1)
        thread.join()

    anyio.run(main)
    writer.engine.dispose()
    engine.dispose()

    ticks = max(sum(name == "run" for name, _ in _parse(chunks)) for chunks in got.values())
    # one read of the run row per tick for all ten streams (a read that was due as the run ended may add
    # one); before, every stream read it on its own: ~STREAMS * ticks
    assert ticks >= 8 and len(run_reads) <= ticks + 2, (len(run_reads), ticks)
    for i, chunks in got.items():
        events = _parse(chunks)
        names = [name for name, _ in events]
        assert names[0] == "run" and names[-1] == "end" and events[-1][1] == {"status": "succeeded"}, names
        points = [p for name, data in events if name == "points" for p in data]
        assert [p["step"] for p in points] == list(range(1, writer.steps + 1)), (i, points)
        assert [p["intensity"] for p in points] == [s / 100 for s in range(1, writer.steps + 1)]
        tables = [data for name, data in events if name == "episodes"]
        assert [e["length"] for e in tables[-1]] == [4 + 3, 3] and tables[-1][-1]["real_steps"] == writer.steps
        assert [e["ended"] for e in tables[-1]] == [True, True] and tables[-1][-1]["success"] is True
        if i == STREAMS - 1:  # the late joiner: everything so far in its first points event
            first = next(data for name, data in events if name == "points")
            assert len(first) >= 4, first
    assert len(state.feeds) == 0  # the feed went with its last stream
