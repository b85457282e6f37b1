"""Service benchmark (issue 5): the replay store and the API on PostgreSQL.

- online: one INSERT + COMMIT per transition, as the recorder writes them (target >= 1000/s);
  also the recorder's whole per-step path on fermi-sim (cancel check, row, episode update, commit,
  and the simulator step itself);
- bulk import of a dataset (binary COPY; target >= 50 000 transitions/s);
- loading 100 000 transitions for training in one query (target <= 1 s);
- API status polling: 50 concurrent clients polling GET /runs/{id} on one uvicorn worker
  (target >= 500 requests/s, p99 <= 50 ms).
The benchmark creates and drops its own database; data are seeded.
"""

from __future__ import annotations

import asyncio
import os
import platform
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg
from sqlalchemy import insert

from agents.data import Transitions
from machine_interface.config import get_machine_config, make_env
from service.auth import create_key
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Dataset, Run, TransitionRow, utcnow
from service.store import Recorder, insert_transitions, load_transitions, pack

ROOT = Path(__file__).resolve().parents[1]
TARGETS = {"online_per_s": 1000, "bulk_per_s": 50_000, "load_100k_s": 1.0, "api_req_per_s": 500, "api_p99_ms": 50}


def seeded_transitions(n: int, seed: int) -> Transitions:
    rng = np.random.default_rng(seed)
    obs = rng.uniform(0, 1, (n, 4))
    actions = rng.uniform(-1 / 12, 1 / 12, (n, 4))
    next_obs = np.clip(obs + actions, 0, 1)
    rewards = -rng.uniform(0, 1, n)
    done = rng.uniform(0, 1, n) < 0.1
    return Transitions(obs, actions, rewards, next_obs, done, np.zeros(n, dtype=bool))


def _fresh_database(admin_url: str, name: str) -> str:
    with psycopg.connect(admin_url, autocommit=True) as conn:
        conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
        conn.execute(f"CREATE DATABASE {name}")
    url = admin_url.rsplit("/", 1)[0].replace("postgresql://", "postgresql+psycopg://") + f"/{name}"
    migrate.upgrade(url)
    return url


def bench_online(url: str, n: int, seed: int) -> dict[str, Any]:
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with sessions() as session:
        run = Run(kind="train", machine="bench", algorithm="bench")
        session.add(run)
        session.commit()
    data = seeded_transitions(n, seed)
    result: dict[str, Any] = {"transitions": n}
    for durable in (True, False):
        connection = engine.connect()  # as the recorder does: one connection, one commit per transition
        if not durable:
            connection.exec_driver_sql("SET synchronous_commit TO off")
            connection.commit()
        start = time.perf_counter()
        _insert_one_by_one(connection, run.id, data)
        elapsed = time.perf_counter() - start
        connection.close()
        key = "durable" if durable else "async_flush"
        result[f"{key}_seconds"], result[f"{key}_per_s"] = elapsed, n / elapsed
    result["per_s"] = result["durable_per_s"]
    # the recorder's whole path on the simulated machine
    env = make_env(get_machine_config("fermi-sim"))
    with sessions() as session:
        run2 = Run(kind="train", machine="fermi-sim", algorithm="bench")
        session.add(run2)
        session.commit()
    recorder = Recorder(env, sessions, run2.id, "fermi-sim")
    rng = np.random.default_rng(seed)
    recorder.reset(seed=seed)
    steps = n // 2
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = recorder.step(rng.uniform(-1 / 12, 1 / 12, 4).astype(np.float32))
        if terminated or truncated:
            recorder.reset()
    recorder_elapsed = time.perf_counter() - start
    recorder.release()
    engine.dispose()
    result.update(recorder_steps=steps, recorder_seconds=recorder_elapsed,
                  recorder_steps_per_s=steps / recorder_elapsed)
    return result


def _insert_one_by_one(connection: Any, run_id: int, data: Transitions) -> None:
    for i in range(len(data)):
        row = {"run_id": run_id, "machine": "bench", "step": i, "obs": pack(data.obs[i]),
               "action": pack(data.actions[i]), "reward": float(data.rewards[i]), "next_obs": pack(data.next_obs[i]),
               "terminated": bool(data.terminated[i]), "truncated": False, "raw_actuators": pack(data.obs[i]),
               "intensity": 1.0 + float(data.rewards[i]), "shots": pack([]), "source": "real", "time": utcnow()}
        connection.execute(insert(TransitionRow), [row])
        connection.commit()


def bench_bulk_and_load(url: str, n: int, seed: int) -> dict[str, Any]:
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    data = seeded_transitions(n, seed)
    with sessions() as session:
        dataset = Dataset(name=f"bench-{seed}", format="npz", n_transitions=n, sha256="-")
        session.add(dataset)
        session.commit()
    start = time.perf_counter()
    insert_transitions(engine, data, dataset_id=dataset.id, machine="bench")
    bulk = time.perf_counter() - start
    loads = []
    for _ in range(3):
        start = time.perf_counter()
        loaded = load_transitions(engine, dataset_ids=[dataset.id])
        loads.append(time.perf_counter() - start)
    exact = bool(np.array_equal(loaded.obs, data.obs) and np.array_equal(loaded.rewards, data.rewards))
    engine.dispose()
    return {"transitions": n, "bulk_seconds": bulk, "bulk_per_s": n / bulk, "load_seconds": loads,
            "load_median_s": statistics.median(loads), "round_trip_exact": exact}


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


async def _client(host: str, port: int, path: str, key: str, deadline: float, latencies: list[float]) -> int:
    """One poller on its own keep-alive connection: a bare HTTP/1.1 GET loop.

    A minimal client on purpose: client and server share the machine's two cores, and a
    general-purpose async client (httpx) spent more CPU per request than the server did.
    """
    reader, writer = await asyncio.open_connection(host, port)
    request = f"GET {path} HTTP/1.1\r\nHost: {host}\r\nAccept: application/json\r\nX-API-Key: {key}\r\n\r\n".encode()
    errors = 0
    try:
        while time.perf_counter() < deadline:
            t = time.perf_counter()
            writer.write(request)
            head = await reader.readuntil(b"\r\n\r\n")
            length = next(int(line.split(b":", 1)[1]) for line in head.split(b"\r\n")
                          if line.lower().startswith(b"content-length:"))
            await reader.readexactly(length)
            latencies.append(time.perf_counter() - t)
            if not head.startswith(b"HTTP/1.1 200"):
                errors += 1
    finally:
        writer.close()
    return errors


async def _poll(host: str, port: int, path: str, key: str, clients: int, seconds: float) -> tuple[list[float], int]:
    latencies: list[float] = []
    deadline = time.perf_counter() + seconds
    errors = await asyncio.gather(*(_client(host, port, path, key, deadline, latencies) for _ in range(clients)))
    return latencies, sum(errors)


def bench_api(url: str, clients: int, seconds: float) -> dict[str, Any]:
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with sessions() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="naf2", status="running",
                  progress={"steps": 123, "budget": 500, "intensity": 0.5})
        session.add(run)
        session.commit()
        _, key = create_key(session, "bench-viewer", "viewer")  # polled as a viewer would, auth included
        session.commit()
    engine.dispose()
    port = _free_port()
    env = {**os.environ, "BEAMTUNE_DATABASE_URL": url, "PYTHONPATH": str(ROOT)}
    env.pop("BEAMTUNE_REDIS_URL", None)
    code = ("import uvicorn; from service.api.app import create_app; "
            f"uvicorn.run(create_app(), host='127.0.0.1', port={port}, log_level='warning', access_log=False)")
    server = subprocess.Popen([sys.executable, "-c", code], env=env, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    path = f"/api/v1/runs/{run.id}"
    try:
        for _ in range(200):
            try:
                if httpx.get(base + path, headers={"X-API-Key": key}, timeout=1).status_code == 200:
                    break
            except httpx.HTTPError:
                time.sleep(0.1)
        asyncio.run(_poll("127.0.0.1", port, path, key, clients, 1.0))  # warm-up
        start = time.perf_counter()
        latencies, errors = asyncio.run(_poll("127.0.0.1", port, path, key, clients, seconds))
        elapsed = time.perf_counter() - start
    finally:
        server.terminate()
        server.wait(10)
    ms = np.asarray(latencies) * 1000
    return {"clients": clients, "seconds": elapsed, "requests": len(latencies), "errors": errors,
            "req_per_s": len(latencies) / elapsed, "p50_ms": float(np.percentile(ms, 50)),
            "p99_ms": float(np.percentile(ms, 99)), "uvicorn_workers": 1,
            "client": "bare asyncio HTTP/1.1 keep-alive, one connection per client", "client_in_same_machine": True}


def run(admin_url: str, *, online: int = 2000, bulk: int = 100_000, clients: int = 50, seconds: float = 10.0,
        seed: int = 0) -> dict[str, Any]:
    name = f"beamtune_bench_service_{os.getpid()}"
    url = _fresh_database(admin_url, name)
    try:
        load_before = os.getloadavg()
        report: dict[str, Any] = {
            "command": (f"beamtune bench service --online {online} --bulk {bulk} --clients {clients} "
                        f"--seconds {seconds} --seed {seed}"),
            "database": "postgresql " + admin_url.split("@")[-1].rsplit("/", 1)[0],
            "cpu_count": os.cpu_count(), "python": platform.python_version(), "load_avg_before": load_before,
            "targets": TARGETS,
        }
        report["online"] = bench_online(url, online, seed)
        report["bulk"] = bench_bulk_and_load(url, bulk, seed)
        report["api"] = bench_api(url, clients, seconds)
        report["load_avg_after"] = os.getloadavg()
        report["met"] = {
            "online_per_s": report["online"]["per_s"] >= TARGETS["online_per_s"],
            "online_async_flush_per_s": report["online"]["async_flush_per_s"] >= TARGETS["online_per_s"],
            "bulk_per_s": report["bulk"]["bulk_per_s"] >= TARGETS["bulk_per_s"],
            "load_100k_s": report["bulk"]["load_median_s"] <= TARGETS["load_100k_s"],
            # an answer other than 200 (a 401, say) is not a served poll: any error fails both
            "api_req_per_s": report["api"]["errors"] == 0 and report["api"]["req_per_s"] >= TARGETS["api_req_per_s"],
            "api_p99_ms": report["api"]["errors"] == 0 and report["api"]["p99_ms"] <= TARGETS["api_p99_ms"],
        }
        return report
    finally:
        with psycopg.connect(admin_url, autocommit=True) as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
