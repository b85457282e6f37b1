"""Service benchmark: the replay store and the API on PostgreSQL (benchmarks/decisions/008-service-storage-issue5.md,
029-api-quiet-machine-and-uvloop.md to 033-polled-answers-shared.md).

- online: one INSERT + COMMIT per transition, as the recorder writes them (target >= 1000/s);
  also the recorder's whole per-step path on fermi-sim (cancel check, row, episode update, commit,
  and the simulator step itself);
- bulk import of a dataset (binary COPY; target >= 50 000 transitions/s);
- loading 100 000 transitions for training in one query (target <= 1 s);
- (a) the highest closed-loop throughput of GET /runs/{id} and GET /machines/{name}/state, in turn,
  for 1 and 2 uvicorn workers (`beamtune serve --workers N`), over a sweep of concurrent clients
  (target >= 500 requests/s with 2 workers);
- (b) latency under an open-loop load of 200 requests/s of the same mix plus 20 SSE streams, while
  a NAF2 training at one torch thread (its own `beamtune worker`) writes its transitions (target
  p99 <= 50 ms, no errors).
The load generator is its own process (benchmarks/service_load.py); each process's CPU is reported
in cores. The benchmark creates and drops its own database; data are seeded.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psutil
import psycopg
from sqlalchemy import insert, update

from agents.data import Transitions
from benchmarks.machine_facts import cpu_model, free_port, git_commit
from machine_interface.config import get_machine_config, make_env
from service.auth import create_key
from service.db import migrate
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import Dataset, Run, RunStatus, TransitionRow, utcnow
from service.runs.requests import RunCreate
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
    with sessions() as session:  # done: a queued run on fermi-sim would hold up the open-loop training behind it
        session.execute(update(Run).where(Run.id == run2.id).values(status=RunStatus.SUCCEEDED, finished_at=utcnow()))
        session.commit()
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


class CpuMeter:
    """CPU seconds each named group of processes used between `start` and `stop`, as cores (1.0 = one core).

    Groups are process trees (a server and its uvicorn workers) or processes found by name (PostgreSQL's
    backends, Redis: shared with whatever else uses them on this machine). `machine` is the whole machine
    as /proc/stat sees it, `others` what no group explains (other users' jobs on a shared machine), and
    `steal` the time the hypervisor gave this virtual machine's cores to someone else."""

    def __init__(self, trees: dict[str, int], by_name: dict[str, str]) -> None:
        self.trees, self.by_name = trees, by_name

    def _groups(self) -> dict[str, list[psutil.Process]]:
        groups: dict[str, list[psutil.Process]] = {}
        for label, pid in self.trees.items():
            root = psutil.Process(pid)
            groups[label] = [root, *root.children(recursive=True)]
        for label, name in self.by_name.items():
            groups[label] = [p for p in psutil.process_iter(["name"]) if p.info["name"] == name]
        return groups

    @staticmethod
    def _seconds(procs: list[psutil.Process]) -> dict[int, float]:
        out: dict[int, float] = {}
        for proc in procs:
            try:
                times = proc.cpu_times()
                out[proc.pid] = times.user + times.system
            except psutil.Error:
                pass
        return out

    def start(self) -> None:
        self.t0 = time.perf_counter()
        self.machine0 = psutil.cpu_times()
        self.before = {label: self._seconds(procs) for label, procs in self._groups().items()}

    def stop(self) -> dict[str, float]:
        wall = time.perf_counter() - self.t0
        after = {label: self._seconds(procs) for label, procs in self._groups().items()}
        shares = {label: sum(sec - self.before[label].get(pid, 0.0) for pid, sec in now.items()) / wall
                  for label, now in after.items()}
        machine1 = psutil.cpu_times()
        busy = sum(getattr(machine1, f) - getattr(self.machine0, f) for f in ("user", "system", "nice", "irq",
                                                                             "softirq"))
        shares["machine"] = busy / wall
        shares["others"] = max(0.0, shares["machine"] - sum(v for k, v in shares.items() if k != "machine"))
        # On a virtual machine the hypervisor can take cores away (another guest's load): that is not this
        # machine's work, but a run with steal is not a run on a quiet 2-core machine, so it is reported.
        shares["steal"] = (getattr(machine1, "steal", 0.0) - getattr(self.machine0, "steal", 0.0)) / wall
        return {k: round(v, 3) for k, v in shares.items()}


def _wait_healthy(base: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.1)
    raise RuntimeError(f"the API at {base} did not come up")


def _service_env(url: str, redis_url: str, prefix: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(BEAMTUNE_DATABASE_URL=url, BEAMTUNE_REDIS_URL=redis_url, BEAMTUNE_QUEUE_PREFIX=prefix,
               PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1", BEAMTUNE_STALE_AFTER_S="60")
    return env


def _serve(env: dict[str, str], workers: int) -> tuple[subprocess.Popen[bytes], int]:
    """`beamtune serve --workers N`, as an operator starts it."""
    port = free_port()
    server = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "serve", "--port", str(port), "--workers",
                               str(workers)], env=env, cwd=ROOT, stderr=subprocess.DEVNULL)
    _wait_healthy(f"http://127.0.0.1:{port}")
    return server, port


def _stop(proc: subprocess.Popen[bytes]) -> None:
    proc.terminate()
    try:
        proc.wait(15)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def _load(args: list[str], meter: CpuMeter | None = None) -> tuple[dict[str, Any], dict[str, float] | None]:
    """Run the load generator in its own process; the others' CPU is measured over its life, its own it reports."""
    proc = subprocess.Popen([sys.executable, "-m", "benchmarks.service_load", *args], cwd=ROOT,
                            env={**os.environ, "PYTHONPATH": str(ROOT)}, stdout=subprocess.PIPE)
    if meter is not None:
        meter.start()
    out, _ = proc.communicate(timeout=600)
    shares = meter.stop() if meter is not None else None
    if proc.returncode != 0:
        raise RuntimeError(f"load generator failed ({proc.returncode})")
    result: dict[str, Any] = json.loads(out)
    if shares is not None:
        shares["load generator"] = round(result["cpu_seconds"] / result["wall_seconds"], 3)
        shares["others"] = round(max(0.0, shares["others"] - shares["load generator"]), 3)
    return result, shares


def _fixture(url: str) -> tuple[int, list[str], str]:
    """A run to poll and keys to poll with (viewers, as a control room's screens; auth included)."""
    engine = make_engine(url)
    with make_sessionmaker(engine)() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="naf2", status="succeeded",
                  progress={"steps": 123, "budget": 500, "intensity": 0.5})
        session.add(run)
        session.commit()
        viewers = [create_key(session, f"bench-viewer-{i}", "viewer")[1] for i in range(4)]
        _, operator = create_key(session, "bench-operator", "operator")
        session.commit()
    engine.dispose()
    return run.id, viewers, operator


ENDPOINTS = {"run": "/api/v1/runs/{run_id}", "state": "/api/v1/machines/fermi-sim/state"}


def _paths(endpoints: tuple[str, ...], run_id: int) -> list[str]:
    return [ENDPOINTS[e].format(run_id=run_id) for e in endpoints]


def bench_throughput(url: str, redis_url: str, fixture: tuple[int, list[str], str], workers: tuple[int, ...],
                     concurrency: tuple[int, ...], seconds: float,
                     endpoints: tuple[str, ...] = ("run", "state")) -> dict[str, Any]:
    """(a) The highest closed-loop throughput of the GET mix for each number of uvicorn workers."""
    run_id, viewers, _ = fixture
    paths = _paths(endpoints, run_id)
    out: dict[str, Any] = {"paths": paths, "concurrency": list(concurrency), "seconds_per_level": seconds}
    for n in workers:
        server, port = _serve(_service_env(url, redis_url, f"bench-{os.getpid()}"), n)
        levels = []
        try:
            _load(["closed", "--port", str(port), *_each("--path", paths), "--key", viewers[0], "--clients", "8",
                   "--seconds", "1", "--warmup", "0"])  # warm-up: imports, connections, caches
            for clients in concurrency:
                meter = CpuMeter({"api": server.pid}, {"postgres": "postgres"})
                result, shares = _load(["closed", "--port", str(port), *_each("--path", paths), "--key", viewers[0],
                                        "--clients", str(clients), "--seconds", str(seconds)], meter)
                levels.append({**result, "cpu_cores": shares, "load_avg": list(os.getloadavg())})
        finally:
            _stop(server)
        best = max(levels, key=lambda r: r["req_per_s"] if r["errors"] == 0 else -1)
        out[f"workers_{n}"] = {"levels": levels, "best_req_per_s": best["req_per_s"], "best_clients": best["clients"],
                               "best_p99_ms": best["p99_ms"], "errors": sum(r["errors"] for r in levels)}
    return out


def _each(flag: str, values: list[str]) -> list[str]:
    return [item for value in values for item in (flag, value)]


def bench_open_loop(url: str, redis_url: str, fixture: tuple[int, list[str], str], workers: int, rate: float,
                    streams: int, seconds: float, seed: int,
                    endpoints: tuple[str, ...] = ("run", "state")) -> dict[str, Any]:
    """(b) Latency at an open-loop `rate` (GET /runs/{id} of a live training and GET /machines/{name}/state,
    in turn) with `streams` SSE streams of the training open, while a NAF2 training at one torch thread
    (its own worker process) writes its transitions."""
    _, viewers, operator = fixture
    env = _service_env(url, redis_url, f"bench-open-{os.getpid()}")
    server, port = _serve(env, workers)
    worker = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "worker", "--queues", "machine"], env=env,
                              cwd=ROOT, stderr=subprocess.DEVNULL)
    base = f"http://127.0.0.1:{port}"
    try:
        body = RunCreate(kind="train", machine="fermi-sim", algorithm="naf2", budget=100_000, seed=seed,
                         verify_episodes=0).model_dump(mode="json", exclude_unset=True)
        run = httpx.post(f"{base}/api/v1/runs", json=body, headers={"X-API-Key": operator}, timeout=30).json()
        run_id = run["id"]
        deadline = time.monotonic() + 120
        while int((_get(base, f"/api/v1/runs/{run_id}", viewers[0]).get("progress") or {}).get("steps", 0)) < 50:
            if time.monotonic() > deadline:
                seen = _get(base, f"/api/v1/runs/{run_id}", viewers[0])
                raise RuntimeError(f"the training did not start writing transitions in 120 s: status "
                                   f"{seen.get('status')}, progress {seen.get('progress')}")
            time.sleep(0.5)
        steps_before = int(_get(base, f"/api/v1/runs/{run_id}", viewers[0])["progress"]["steps"])
        paths = _paths(endpoints, run_id)
        meter = CpuMeter({"api": server.pid, "training worker": worker.pid},
                         {"postgres": "postgres", "redis": "redis-server"})
        t0 = time.perf_counter()
        result, shares = _load(["open", "--port", str(port), *_each("--path", paths), *_each("--key", viewers),
                                "--rate", str(rate), "--seconds", str(seconds), "--warmup", "2",
                                "--stream-path", f"/api/v1/runs/{run_id}/events", "--streams", str(streams),
                                "--seed", str(seed)], meter)
        wall = time.perf_counter() - t0
        steps_after = int(_get(base, f"/api/v1/runs/{run_id}", viewers[0])["progress"]["steps"])
        httpx.post(f"{base}/api/v1/runs/{run_id}/cancel", headers={"X-API-Key": operator}, timeout=30)
    finally:
        _stop(worker)
        _stop(server)
    return {**result, "uvicorn_workers": workers, "cpu_cores": shares, "load_avg": list(os.getloadavg()),
            "training": {"algorithm": "naf2", "torch_threads": 1, "transitions_per_s": (steps_after - steps_before)
                         / wall}}


def _get(base: str, path: str, key: str) -> dict[str, Any]:
    answer: dict[str, Any] = httpx.get(f"{base}{path}", headers={"X-API-Key": key}, timeout=30).json()
    return answer


def run(admin_url: str, *, online: int = 2000, bulk: int = 100_000, workers: tuple[int, ...] = (1, 2),
        concurrency: tuple[int, ...] = (4, 8, 16, 32, 64), seconds: float = 5.0, rate: float = 200.0,
        streams: int = 20, open_seconds: float = 20.0, redis_url: str = "redis://127.0.0.1:6379/0",
        seed: int = 0, store: bool = True, endpoints: tuple[str, ...] = ("run", "state")) -> dict[str, Any]:
    name = f"beamtune_bench_service_{os.getpid()}"
    url = _fresh_database(admin_url, name)
    try:
        load_before = os.getloadavg()
        workers_arg = ",".join(map(str, workers))
        concurrency_arg = ",".join(map(str, concurrency))
        report: dict[str, Any] = {
            "command": (f"beamtune bench service --online {online} --bulk {bulk} --workers {workers_arg} "
                        f"--concurrency {concurrency_arg} --seconds {seconds:g} --rate {rate:g} --streams {streams} "
                        f"--open-seconds {open_seconds:g} --endpoints {','.join(endpoints)} --seed {seed}"
                        + ("" if store else " --no-store")),
            "database": "postgresql " + admin_url.split("@")[-1].rsplit("/", 1)[0],
            "commit": git_commit(), "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
            "python": platform.python_version(), "load_avg_before": load_before,
            "targets": TARGETS,
        }
        if store:
            report["online"] = bench_online(url, online, seed)
            report["bulk"] = bench_bulk_and_load(url, bulk, seed)
        fixture = _fixture(url)
        report["throughput"] = bench_throughput(url, redis_url, fixture, workers, concurrency, seconds, endpoints)
        report["open_loop"] = bench_open_loop(url, redis_url, fixture, max(workers), rate, streams, open_seconds,
                                              seed, endpoints)
        report["load_avg_after"] = os.getloadavg()
        met: dict[str, bool] = {}
        if store:
            met.update({
                "online_per_s": report["online"]["per_s"] >= TARGETS["online_per_s"],
                "online_async_flush_per_s": report["online"]["async_flush_per_s"] >= TARGETS["online_per_s"],
                "bulk_per_s": report["bulk"]["bulk_per_s"] >= TARGETS["bulk_per_s"],
                "load_100k_s": report["bulk"]["load_median_s"] <= TARGETS["load_100k_s"],
            })
        best = report["throughput"].get("workers_2", report["throughput"][f"workers_{max(workers)}"])
        open_loop = report["open_loop"]
        # an answer other than 200 (a 401, say) is not a served request: any error fails the target
        met["api_req_per_s_2_workers"] = best["errors"] == 0 and best["best_req_per_s"] >= TARGETS["api_req_per_s"]
        met["open_loop_p99_ms"] = open_loop["errors"] == 0 and (open_loop["p99_ms"] or 1e9) <= TARGETS["api_p99_ms"]
        report["met"] = met
        return report
    finally:
        with psycopg.connect(admin_url, autocommit=True) as conn:
            conn.execute(f"DROP DATABASE IF EXISTS {name} WITH (FORCE)")
