"""The load generator of `bench service`, run as its own process so that its CPU is counted apart
from the server's (`python -m benchmarks.service_load closed|open ...`; prints one JSON object).

- closed: `--clients` pollers, each on its own keep-alive connection, send the next request when
  the last answer arrived (throughput; latency is then clients / throughput, i.e. queueing);
- open: requests arrive at `--rate` per second (Poisson, seeded) whatever the server does, each on
  an idle keep-alive connection or a new one, plus `--streams` server-sent-event streams held open
  for the whole run. A request's latency runs from its *scheduled* time, so a stalled generator or
  server shows up in the figures instead of silently lowering the rate (no coordinated omission).

A bare asyncio HTTP/1.1 client on purpose: it shares two cores with the server, and a
general-purpose async client (httpx) spent more CPU per request than the server did.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import random
import sys
import time
from typing import Any


class Connection:
    def __init__(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.reader, self.writer = reader, writer

    @classmethod
    async def open(cls, host: str, port: int) -> Connection:
        reader, writer = await asyncio.open_connection(host, port)
        return cls(reader, writer)

    async def get(self, host: str, path: str, key: str) -> int:
        """One GET; returns the status code after reading the whole body (Content-Length or chunked)."""
        self.writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAccept: application/json\r\n"
                          f"X-API-Key: {key}\r\n\r\n".encode())
        head = await self.reader.readuntil(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split(b" ", 2)[1])
        headers = {k.strip().lower(): v.strip() for k, _, v in (line.partition(b":") for line in lines[1:] if line)}
        if b"content-length" in headers:
            await self.reader.readexactly(int(headers[b"content-length"]))
        elif headers.get(b"transfer-encoding") == b"chunked":
            while True:
                size = int((await self.reader.readuntil(b"\r\n")).strip(), 16)
                await self.reader.readexactly(size + 2)
                if size == 0:
                    break
        return status

    def close(self) -> None:
        self.writer.close()


def _percentiles(latencies: list[float]) -> dict[str, float | None]:
    if not latencies:
        return {"p50_ms": None, "p90_ms": None, "p99_ms": None, "max_ms": None}
    ordered = sorted(latencies)

    def at(q: float) -> float:
        return ordered[min(len(ordered) - 1, int(q * len(ordered)))] * 1000

    return {"p50_ms": at(0.5), "p90_ms": at(0.9), "p99_ms": at(0.99), "max_ms": ordered[-1] * 1000}


async def closed_loop(host: str, port: int, paths: list[str], key: str, clients: int, seconds: float,
                      warmup: float = 1.0) -> dict[str, Any]:
    latencies: list[float] = []
    errors = 0
    start = time.perf_counter()
    measure_from, deadline = start + warmup, start + warmup + seconds

    async def poller(index: int) -> None:
        nonlocal errors
        connection = await Connection.open(host, port)
        i = index
        try:
            while (now := time.perf_counter()) < deadline:
                status = await connection.get(host, paths[i % len(paths)], key)
                i += 1
                if now >= measure_from:
                    latencies.append(time.perf_counter() - now)
                    errors += status != 200
        finally:
            connection.close()

    await asyncio.gather(*(poller(i) for i in range(clients)))
    return {"mode": "closed", "clients": clients, "seconds": seconds, "requests": len(latencies), "errors": errors,
            "req_per_s": len(latencies) / seconds, **_percentiles(latencies)}


async def _stream(host: str, port: int, path: str, key: str, deadline: float, out: dict[str, int]) -> None:
    """One SSE stream held open until the deadline; counts events, and an error if it fails or ends early."""
    try:
        reader, writer = await asyncio.open_connection(host, port)
        writer.write(f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAccept: text/event-stream\r\nX-API-Key: {key}\r\n\r\n"
                     .encode())
        head = await reader.readuntil(b"\r\n\r\n")
        if not head.startswith(b"HTTP/1.1 200"):
            out["errors"] += 1
            writer.close()
            return
        out["open"] += 1
        while time.perf_counter() < deadline:
            try:
                chunk = await asyncio.wait_for(reader.read(65536), timeout=max(0.01, deadline - time.perf_counter()))
            except TimeoutError:
                break
            if not chunk:
                out["errors"] += 1  # the server ended the stream before the run did
                break
            out["events"] += chunk.count(b"event: ")
        writer.close()
    except (OSError, asyncio.IncompleteReadError):
        out["errors"] += 1


async def open_loop(host: str, port: int, paths: list[str], keys: list[str], rate: float, seconds: float,
                    stream_path: str | None, streams: int, seed: int = 0, warmup: float = 2.0) -> dict[str, Any]:
    rng = random.Random(seed)
    idle: list[Connection] = []
    latencies: list[float] = []
    by_path: dict[str, list[float]] = {p.split("?")[0]: [] for p in paths}
    errors = {"status": 0, "connection": 0}
    statuses: dict[int, int] = {}
    opened = 0
    start = time.perf_counter()
    measure_from, deadline = start + warmup, start + warmup + seconds
    sse = {"open": 0, "events": 0, "errors": 0}
    stream_tasks = [asyncio.create_task(_stream(host, port, stream_path, keys[i % len(keys)], deadline, sse))
                    for i in range(streams)] if stream_path else []

    async def one(scheduled: float, path: str, key: str) -> None:
        nonlocal opened
        status = None
        for attempt in range(2):
            # A kept-alive connection the server has meanwhile closed (uvicorn closes idle ones after 5 s)
            # fails before any answer: like any HTTP client, retry the GET once on a new connection.
            reused = bool(idle) and attempt == 0
            try:
                if reused:
                    connection = idle.pop()
                else:
                    connection = await Connection.open(host, port)
                    opened += 1
                status = await connection.get(host, path, key)
                idle.append(connection)
                break
            except (OSError, asyncio.IncompleteReadError, ValueError):
                if not reused:
                    break
        if status is None:
            if scheduled >= measure_from:
                errors["connection"] += 1
            return
        if scheduled >= measure_from:
            latency = time.perf_counter() - scheduled
            latencies.append(latency)
            by_path[path.split("?")[0]].append(latency)
            errors["status"] += status != 200
            statuses[status] = statuses.get(status, 0) + 1

    tasks = []
    scheduled, i = start, 0
    while scheduled < deadline:
        delay = scheduled - time.perf_counter()
        if delay > 0:
            await asyncio.sleep(delay)
        tasks.append(asyncio.create_task(one(scheduled, paths[i % len(paths)], keys[i % len(keys)])))
        i += 1
        scheduled += rng.expovariate(rate)
    await asyncio.gather(*tasks)
    await asyncio.gather(*stream_tasks)
    for connection in idle:
        connection.close()
    measured = len(latencies)
    return {"mode": "open", "rate": rate, "seconds": seconds, "requests": measured,
            "achieved_req_per_s": measured / seconds, "errors": errors["status"] + errors["connection"] + sse["errors"],
            "errors_by_kind": {**errors, "sse": sse["errors"]}, "statuses": statuses, "connections_opened": opened,
            **_percentiles(latencies),
            "by_path": {p: _percentiles(v) | {"requests": len(v)} for p, v in by_path.items()},
            "sse": {"streams": streams, "opened": sse["open"], "events": sse["events"]}}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="bench service's load generator (prints one JSON object)")
    parser.add_argument("mode", choices=("closed", "open"))
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True)
    parser.add_argument("--path", action="append", required=True, help="paths, used in turn (repeatable)")
    parser.add_argument("--key", action="append", required=True, help="API keys, used in turn (repeatable)")
    parser.add_argument("--clients", type=int, default=16)
    parser.add_argument("--rate", type=float, default=200.0)
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--warmup", type=float, default=1.0)
    parser.add_argument("--stream-path", default=None)
    parser.add_argument("--streams", type=int, default=0)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    wall0, cpu0 = time.perf_counter(), time.process_time()
    if args.mode == "closed":
        result = asyncio.run(closed_loop(args.host, args.port, args.path, args.key[0], args.clients, args.seconds,
                                         args.warmup))
    else:
        result = asyncio.run(open_loop(args.host, args.port, args.path, args.key, args.rate, args.seconds,
                                       args.stream_path, args.streams, args.seed, args.warmup))
    result.update(cpu_seconds=time.process_time() - cpu0, wall_seconds=time.perf_counter() - wall0)
    json.dump(result, sys.stdout)


if __name__ == "__main__":
    main()
