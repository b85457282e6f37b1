"""Live event streams against a real uvicorn server: a stream holds no database
connection or thread between its updates, and beyond a cap per API key (and one for the server)
a new stream is refused with 429 and a message.

Before: each stream held a pooled connection and a thread-pool thread for its whole life, so 45
streams made /health take 6.5 s and 150 exhausted the pool. Here 52 streams are open at once:
more than anyio's 40 threads and than the PostgreSQL pool (20 + 30 overflow).
"""

from __future__ import annotations

import asyncio
import time
from pathlib import Path

import httpx
import pytest

from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Run, utcnow
from tests.ux.conftest import serve_api

KEYS, PER_KEY = 13, 4
TOTAL = KEYS * PER_KEY
EVENTS = "/api/v1/runs/{}/events"


def _running_run(url: str) -> int:
    """A run that stays running for the test (no job behind it; the reaper is told to wait an hour)."""
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        run = Run(kind="correct", machine="fermi-sim", algorithm="cobyla", budget=10, status="running",
                  started_at=utcnow(), heartbeat_at=utcnow())
        session.add(run)
        session.commit()
        run_id = run.id
    engine.dispose()
    return run_id


async def _streams(base: str, tokens: dict[str, str], run_id: int) -> dict[str, object]:
    seen: dict[str, object] = {}
    limits = httpx.Limits(max_connections=200, max_keepalive_connections=50)
    async with httpx.AsyncClient(base_url=base, timeout=10, limits=limits) as client:

        async def stream(key: str) -> httpx.Response:
            request = client.build_request("GET", EVENTS.format(run_id), params={"interval": 1},
                                           headers={"X-API-Key": tokens[key]})
            return await client.send(request, stream=True)

        async def refused(key: str) -> tuple[int, str]:
            response = await stream(key)
            try:  # a stream that was not refused would never end: read it with a deadline
                return response.status_code, (await asyncio.wait_for(response.aread(), 5)).decode()
            except TimeoutError:
                return response.status_code, "(a stream)"
            finally:
                await response.aclose()

        open_streams, lines = [], []  # the line iterators are kept: dropping one closes its connection
        for i in range(KEYS):
            for _ in range(PER_KEY):
                response = await stream(f"viewer{i}")
                assert response.status_code == 200, await response.aread()
                lines.append(response.aiter_lines())
                assert await anext(lines[-1]) == "event: run"  # it streams, first update read
                open_streams.append(response)
        seen["per_key"] = await refused("viewer0")
        seen["total"] = await refused("extra")
        latencies = []
        for _ in range(5):
            start = time.monotonic()
            health = await client.get("/health")
            run = await client.get(f"/api/v1/runs/{run_id}", headers={"X-API-Key": tokens["extra"]})
            latencies.append(time.monotonic() - start)
            assert health.status_code == 200 and health.json()["status"] == "ok", health.text
            assert run.status_code == 200 and run.json()["status"] == "running", run.text
        seen["latency"] = max(latencies)
        # a stream that ends (the viewer closes it) gives its slot back
        await open_streams.pop(0).aclose()
        deadline = time.monotonic() + 5
        while True:
            again = await stream("viewer0")
            if again.status_code == 200 or time.monotonic() > deadline:
                break
            await again.aclose()
            await asyncio.sleep(0.1)
        seen["reopened"] = again.status_code
        open_streams.append(again)
        for response in open_streams:
            await response.aclose()
    return seen


@pytest.mark.slow
def test_many_streams_leave_the_api_responsive_and_the_cap_answers_429(db_url: str, tmp_path: Path) -> None:
    run_id = _running_run(db_url)
    keys = {f"viewer{i}": "viewer" for i in range(KEYS)} | {"extra": "viewer"}
    env = {"BEAMTUNE_MAX_STREAMS_PER_KEY": str(PER_KEY), "BEAMTUNE_MAX_STREAMS": str(TOTAL),
           "BEAMTUNE_OPERATOR_STREAMS": "0", "BEAMTUNE_STALE_AFTER_S": "3600"}  # the caps, all slots viewers'

    with serve_api(tmp_path, keys, database_url=db_url, env=env) as (base, tokens):
        seen = asyncio.run(_streams(base, tokens, run_id))
    status, detail = seen["per_key"]  # type: ignore[misc]
    assert status == 429 and "viewer0" in detail and f"BEAMTUNE_MAX_STREAMS_PER_KEY={PER_KEY}" in detail, detail
    status, detail = seen["total"]  # type: ignore[misc]
    assert status == 429 and f"BEAMTUNE_MAX_STREAMS={TOTAL}" in detail, detail
    assert seen["latency"] < 1.0, f"/health and GET /runs/{{id}} took {seen['latency']:.2f} s with {TOTAL} streams"
    assert seen["reopened"] == 200


def test_viewers_cannot_take_the_slots_kept_for_operators() -> None:
    """100 viewer streams used to lock an operator out of the live view: the cap was one for all roles."""
    from fastapi import HTTPException

    from service.api.streams import StreamSlots

    slots = StreamSlots()
    for i in range(9):
        slots.take(f"viewer-{i}", per_key=10, total=10, reserve=1, viewer=True)
    with pytest.raises(HTTPException) as refused:
        slots.take("viewer-9", per_key=10, total=10, reserve=1, viewer=True)
    assert refused.value.status_code == 429 and "BEAMTUNE_OPERATOR_STREAMS=1" in refused.value.detail
    slots.take("operator", per_key=10, total=10, reserve=1)  # the kept slot
    with pytest.raises(HTTPException) as full:
        slots.take("admin", per_key=10, total=10, reserve=1)
    assert "BEAMTUNE_MAX_STREAMS=10" in full.value.detail
    slots.give_back("viewer-0", viewer=True)
    slots.take("viewer-9", per_key=10, total=10, reserve=1, viewer=True)
    assert slots.viewers == 9 and slots.total == 10
