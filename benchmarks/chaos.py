"""Chaos soak (`beamtune bench chaos --minutes 10 --json F`): the deployed service under a seeded
fault schedule, judged on what the machines and the database show afterwards.

Everything runs on this machine, on loopback, and belongs to the soak: a private PostgreSQL cluster
(initdb; the only kind that may be restarted) and a private Redis (no persistence, so a restart
forgets every key), 2 API processes (`beamtune serve`), 3 `beamtune worker` processes, the
`beamtune scheduler` with one schedule due inside the soak, a simulated machine and a TANGO machine
(the real PyTango device server of machine_interface.tango_sim_server, whose hardware keeps its own
write log). A client submits corrections, trainings and verifications to both machines through both
APIs with an operator key while the faults come: a busy worker paused (SIGSTOP) past the lease and
woken, a busy worker killed (SIGKILL, and a fresh one started to keep 3), Redis and PostgreSQL
restarts, a resume storm (trainings cancelled and resumed in quick turns). Then the client stops,
the queue drains for a bounded time and the report is written.

Progress of a machine: one of its runs changes status, or a transition of it is committed (the
monitor reads both from the database every half second). A stall is a stretch with queued work on
the machine and no progress; the target is that none after the last outage lasts a lease.

Every loop is bounded in count or time, and every process started here is in its own process group,
killed in a `finally` whatever happened.
"""

from __future__ import annotations

import argparse
import contextlib
import datetime as dt
import json
import os
import platform
import random
import re
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import psycopg

from benchmarks.machine_facts import cpu_model, free_port, git_commit

ROOT = Path(__file__).resolve().parents[1]
API = "/api/v1"
SIM, TANGO = "chaos-sim", "chaos-tango"
MACHINES = (SIM, TANGO)
# Test-speed liveness: a pause past the lease is seconds, not minutes; the report reads the lease back
# from the service's own settings under this environment.
SERVICE_TIMINGS = {"BEAMTUNE_HEARTBEAT_S": "0.5", "BEAMTUNE_STALE_AFTER_S": "5", "BEAMTUNE_LOCK_LEASE_S": "5"}
FAULTS = ("pause", "kill", "redis", "redis", "postgres", "postgres", "storm")
OUTAGES = ("redis", "postgres")
WORKERS = 3
ACTIVE = ("queued", "running", "paused")
FINISHED = ("succeeded", "not_reached", "failed", "cancelled")
STARTUP_S = 240.0  # two APIs and three workers importing torch on two busy cores
# Small budgets: a 10-minute soak on 2 cores must finish many runs, not a few long ones.
TRAIN = {"algorithm": "naf2", "budget": 30, "verify_episodes": 0, "checkpoint_every": 10}
CORRECT = {"algorithm": "cobyla", "budget": 12}
VERIFY_EPISODES = 2
MAX_ACTIVE_PER_MACHINE = 4  # the client waits rather than queue without bound
EXCEPTION_LINE = re.compile(r"^[A-Za-z_][\w.]*(Error|Exception|Exit|Interrupt)\b[^ ]*:? ")


def until(condition: Callable[[], Any], timeout: float, what: str, every: float = 0.2) -> Any:
    deadline = time.monotonic() + timeout
    while True:
        with contextlib.suppress(Exception):
            value = condition()
            if value:
                return value
        if time.monotonic() > deadline:
            raise RuntimeError(f"{what}: not within {timeout:g} s")
        time.sleep(every)


class Processes:
    """Every process the soak starts, each the leader of its own process group (its children die with it)."""

    def __init__(self, logs: Path) -> None:
        self.logs = logs
        self.started: list[subprocess.Popen[bytes]] = []
        self.labels: dict[int, str] = {}

    def spawn(self, label: str, args: list[str], env: dict[str, str] | None = None,
              user: str | None = None, cwd: Path = ROOT) -> subprocess.Popen[bytes]:
        log = (self.logs / f"{label}.log").open("ab")
        proc = subprocess.Popen(args, env=env, cwd=cwd, stdout=log, stderr=subprocess.STDOUT,
                                start_new_session=True, user=user)
        log.close()
        self.started.append(proc)
        self.labels[proc.pid] = label
        return proc

    def last_error(self, proc: subprocess.Popen[bytes]) -> str | None:
        """Why a process exited, as its log says: the last exception line (`SomeError: ...`), else its last
        line that is not a traceback's frame."""
        with contextlib.suppress(OSError):
            lines = (self.logs / f"{self.labels[proc.pid]}.log").read_text(errors="replace").splitlines()
            plain = [line for line in lines if line.strip() and not line.startswith((" ", "\t", "(Background"))]
            errors = [line for line in plain if EXCEPTION_LINE.match(line)]
            found = errors or plain
            return found[-1][:300] if found else None
        return None

    @staticmethod
    def kill(proc: subprocess.Popen[bytes], sig: int = signal.SIGKILL) -> None:
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        with contextlib.suppress(subprocess.TimeoutExpired):
            proc.wait(10)

    def kill_all(self) -> None:
        for proc in self.started:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGCONT)  # a paused one cannot die otherwise
            self.kill(proc)

    def left_running(self) -> list[int]:
        """Process groups of ours that still have a member (none after kill_all)."""
        alive = []
        for proc in self.started:
            try:
                os.killpg(proc.pid, 0)
                alive.append(proc.pid)
            except (ProcessLookupError, PermissionError):
                pass
        return alive


class PrivatePostgres:
    """A PostgreSQL cluster of the soak's own on a free port: it may be stopped and restarted, the
    system's may not. As root, the cluster runs as the `postgres` user (initdb refuses root)."""

    def __init__(self, procs: Processes, folder: Path) -> None:
        self.procs, self.folder, self.port = procs, folder / "pg", free_port()
        self.user = "postgres" if os.geteuid() == 0 else None
        self.proc: subprocess.Popen[bytes] | None = None

    def init(self) -> None:
        self.folder.mkdir()
        if self.user:
            shutil.chown(self.folder, self.user, self.user)
        subprocess.run(["initdb", "-D", str(self.folder), "-U", "postgres", "--auth=trust", "-E", "UTF8"],
                       check=True, capture_output=True, user=self.user, timeout=120, cwd=self.folder)

    def start(self) -> None:
        # fsync off: a restart here is a clean fast shutdown, never a crash of the host
        self.proc = self.procs.spawn("postgres", [
            "postgres", "-D", str(self.folder), "-p", str(self.port), "-k", str(self.folder),
            "-c", "listen_addresses=127.0.0.1", "-c", "fsync=off", "-c", "max_connections=300"], user=self.user,
            cwd=self.folder)
        until(self.answers, 60, "postgres start")

    def answers(self) -> bool:
        with psycopg.connect(self.admin_url, connect_timeout=2):
            return True

    def stop(self) -> None:
        """A fast shutdown: every session is terminated, nothing more is accepted."""
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(30)
            except subprocess.TimeoutExpired:
                Processes.kill(self.proc)

    @property
    def admin_url(self) -> str:
        return f"postgresql://postgres@127.0.0.1:{self.port}/postgres"

    @property
    def dsn(self) -> str:
        """The soak's database, for psycopg (the monitor and the report read it directly)."""
        return f"postgresql://postgres@127.0.0.1:{self.port}/chaos"

    def url(self, database: str) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"


class PrivateRedis:
    """redis-server without persistence, as deployed: a restart forgets every key."""

    def __init__(self, procs: Processes) -> None:
        self.procs, self.port = procs, free_port()
        self.url = f"redis://127.0.0.1:{self.port}/0"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> None:
        import redis

        self.proc = self.procs.spawn("redis", ["redis-server", "--port", str(self.port), "--bind", "127.0.0.1",
                                               "--save", "", "--appendonly", "no"])
        client = redis.Redis.from_url(self.url, socket_timeout=1)
        until(client.ping, 20, "redis-server start")

    def kill(self) -> None:
        if self.proc is not None:
            Processes.kill(self.proc)


class TangoDevice:
    """machine_interface.tango_sim_server on a free port; its hardware appends every axis write to `write_log`."""

    def __init__(self, procs: Processes, folder: Path) -> None:
        self.procs, self.port = procs, free_port()
        self.write_log = folder / "tango_writes.log"
        self.stdout = folder / "logs" / "tango.log"
        self.options = {"state_file": str(folder / "tango_state.json"), "write_log": str(self.write_log)}

    def start(self, env: dict[str, str]) -> None:
        self.proc = self.procs.spawn("tango", [sys.executable, "-m", "machine_interface.tango_sim_server",
                                               str(self.port)],
                                     env={**env, "BEAMTUNE_HW_SIM": json.dumps(self.options)})
        until(lambda: "tango://" in self.stdout.read_text(), 60, "TANGO device server start")

    def device(self, name: str) -> str:
        return f"tango://127.0.0.1:{self.port}/sim/fermi/{name}#dbase=no"

    def machines_toml(self) -> str:
        """The machines file: the simulated machine and this TANGO machine (test-speed timings)."""
        actuators = "".join(f'[[machines.actuators]]\ndevice = "{self.device(m)}"\nattribute = "{a}"\n'
                            for m in ("tt1", "tt2") for a in ("tip", "tilt"))
        return (f'[[machines]]\nname = "{SIM}"\nbackend = "fermi_sim"\n\n'
                f'[[machines]]\nname = "{TANGO}"\nbackend = "tango"\nsettle_s = 0.0\n'
                "reference = [131072.0, 131072.0, 131072.0, 131072.0]\nhalf_range = 3000.0\nmax_step = 500.0\n"
                "limits = [[0, 262144], [0, 262144], [0, 262144], [0, 262144]]\n"
                "beam_poll_s = 0.05\nreadback_wait_s = 0.01\ntimeout_s = 1.0\nreconnect_wait_s = 1.0\n"
                f'{actuators}[machines.objective]\ndevice = "{self.device("i0")}"\ncommand = "GetShots"\nshots = 25\n'
                f'[machines.beam]\ndevice = "{self.device("charge")}"\nattribute = "charge"\nthreshold = 100.0\n'
                "wait_after_return_s = 0.2\n")


@dataclass
class Traffic:
    """Every API answer the soak got: when, from which request, with which status (None: no answer)."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    answers: list[tuple[float, float, str, int | None]] = field(default_factory=list)

    def call(self, client: httpx.Client, method: str, path: str, **kwargs: Any) -> httpx.Response | None:
        t0 = time.monotonic()
        try:
            response = client.request(method, path, **kwargs)
        except httpx.HTTPError:
            response = None
        with self.lock:
            self.answers.append((t0, time.monotonic(), f"{method} {path.split('?')[0]}",
                                 None if response is None else response.status_code))
        return response

    def summary(self, outages: list[tuple[str, float, float]], grace_s: float) -> dict[str, Any]:
        def during(a: tuple[float, float, str, int | None]) -> bool:
            return any(a[0] <= t1 + grace_s and a[1] >= t0 for _, t0, t1 in outages)

        with self.lock:
            answers = list(self.answers)
        statuses: dict[str, int] = {}
        for *_, status in answers:
            statuses[str(status)] = statuses.get(str(status), 0) + 1
        other_5xx = [a for a in answers if a[3] is not None and a[3] >= 500 and a[3] != 503]
        return {
            "requests": len(answers), "statuses": dict(sorted(statuses.items())),
            "5xx_other_than_503": len(other_5xx),
            "5xx_other_than_503_during_outage": sum(1 for a in other_5xx if during(a)),
            "5xx_other_than_503_examples": sorted({f"{a[2]} -> {a[3]}" for a in other_5xx})[:10],
            "503": sum(1 for a in answers if a[3] == 503),
            "503_during_outage": sum(1 for a in answers if a[3] == 503 and during(a)),
            "no_answer": sum(1 for a in answers if a[3] is None),
            "no_answer_during_outage": sum(1 for a in answers if a[3] is None and during(a)),
            "outage_grace_s": grace_s,
        }


class Monitor(threading.Thread):
    """Samples, every `period` s, each machine's runs (id, status) and its newest committed transition."""

    def __init__(self, dsn: str, period: float = 0.5) -> None:
        super().__init__(name="chaos-monitor", daemon=True)
        self.dsn, self.period = dsn, period
        self.stop = threading.Event()
        self.samples: list[tuple[float, dict[str, tuple[int, Any]] | None]] = []

    def run(self) -> None:
        conn: psycopg.Connection[Any] | None = None
        while not self.stop.wait(self.period):
            try:
                if conn is None:
                    conn = psycopg.connect(self.dsn, connect_timeout=2, autocommit=True,
                                           options="-c statement_timeout=2000")
                runs = conn.execute("SELECT machine, id, status FROM runs WHERE machine = ANY(%s) ORDER BY id",
                                    (list(MACHINES),)).fetchall()
                newest = dict(conn.execute("SELECT machine, max(id) FROM transitions WHERE machine = ANY(%s) "
                                           "GROUP BY machine", (list(MACHINES),)).fetchall())
                sample = {}
                for machine in MACHINES:
                    mine = tuple((i, s) for m, i, s in runs if m == machine)
                    sample[machine] = (sum(1 for _, s in mine if s == "queued"), (mine, newest.get(machine)))
                self.samples.append((time.monotonic(), sample))
            except psycopg.Error:
                self.samples.append((time.monotonic(), None))
                with contextlib.suppress(Exception):
                    if conn is not None:
                        conn.close()
                conn = None
        if conn is not None:
            conn.close()

    def longest_stall(self, machine: str, since: float) -> dict[str, Any]:
        """The longest stretch after `since` with queued work on `machine` and no progress (samples the
        database did not answer neither end nor prove progress)."""
        longest, at, start, last = 0.0, None, None, None
        for t, sample in self.samples:
            if t < since or sample is None:
                continue
            queued, signature = sample[machine]
            if queued and signature == last and start is not None:
                if t - start > longest:
                    longest, at = t - start, start
            else:
                start = t if queued else None
            last = signature
        return {"longest_s": round(longest, 2), "from_s": None if at is None else round(at - since, 2)}


class Soak:
    def __init__(self, minutes: float, seed: int, faults: tuple[str, ...], drain_s: float, folder: Path,
                 log: Callable[[str], None]) -> None:
        self.minutes, self.seed, self.faults, self.drain_s, self.folder, self.say = (
            minutes, seed, faults, drain_s, folder, log)
        (folder / "logs").mkdir(parents=True, exist_ok=True)
        self.procs = Processes(folder / "logs")
        self.pg = PrivatePostgres(self.procs, folder)
        self.redis = PrivateRedis(self.procs)
        self.tango = TangoDevice(self.procs, folder)
        self.rng = random.Random(seed)  # the plan and the outages' lengths: the same for a seed, whatever runs
        self.victims = random.Random(seed + 2)  # which busy worker (the choice depends on how many are busy)
        self.traffic = Traffic()
        self.fault_log: list[dict[str, Any]] = []
        self.outages: list[tuple[str, float, float]] = []
        self.workers: list[subprocess.Popen[bytes]] = []
        self.workers_started = 0
        self.tracked: dict[int, dict[str, Any]] = {}  # run id -> kind, machine, last seen status, policy
        self.tracked_lock = threading.Lock()
        self.kills_by_machine = {m: 0 for m in MACHINES}
        self.killed: set[int] = set()  # workers the soak killed (the others should live to the end)
        self.unprompted: list[dict[str, Any]] = []  # workers that exited by themselves, restarted as compose would
        self.workers_lock = threading.Lock()
        self.stop_client = threading.Event()

    # -- the stack -----------------------------------------------------------------------------------
    def start(self) -> None:
        os.chmod(self.folder, 0o755)  # the cluster's user must reach its folder
        self.say("private PostgreSQL cluster, Redis and TANGO device server")
        self.pg.init()
        self.pg.start()
        with psycopg.connect(self.pg.admin_url, autocommit=True) as conn:
            conn.execute("CREATE DATABASE chaos")
        self.url = self.pg.url("chaos")
        from service.db import migrate

        migrate.upgrade(self.url)
        self.redis.start()
        base = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
        base.update(PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
        self.tango.start(base)
        machines = self.folder / "machines.toml"
        machines.write_text(self.tango.machines_toml())
        self.env = {**base, "BEAMTUNE_DATABASE_URL": self.url, "BEAMTUNE_REDIS_URL": self.redis.url,
                    "BEAMTUNE_QUEUE_PREFIX": "chaos", "BEAMTUNE_MACHINES": str(machines), **SERVICE_TIMINGS}
        self.lease_s = self._settings().lock_lease_s
        self.operator = self._key("chaos-operator", "operator")
        self.admin = self._key("chaos-admin", "admin")  # schedules are an admin's
        self.say("2 APIs, 3 workers, the scheduler")
        self.ports = [free_port(), free_port()]
        for i, port in enumerate(self.ports):
            self.procs.spawn(f"api-{i}", [sys.executable, "-m", "beamtune_cli", "serve", "--port", str(port)],
                             env=self.env)
        self.workers = [self._worker() for _ in range(WORKERS)]
        self.scheduler = self.procs.spawn("scheduler", [sys.executable, "-m", "beamtune_cli", "scheduler",
                                                        "--interval", "1"], env=self.env)
        headers = {"X-API-Key": self.operator}
        self.clients = [httpx.Client(base_url=f"http://127.0.0.1:{p}{API}", headers=headers, timeout=10)
                        for p in self.ports]
        for client in self.clients:
            until(partial(_healthy, client), STARTUP_S, "API start", every=0.5)
        until(lambda: len(self.clients[0].get("/health").json()["workers"]) >= WORKERS, STARTUP_S,
              "3 workers registered", every=0.5)

    def _settings(self) -> Any:
        from service.settings import Settings

        saved = dict(os.environ)
        try:
            os.environ.update(self.env)
            return Settings()
        finally:
            os.environ.clear()
            os.environ.update(saved)

    def _key(self, name: str, role: str) -> str:
        from service.auth import create_key
        from service.db.engine import make_engine, make_sessionmaker

        engine = make_engine(self.url)
        try:
            with make_sessionmaker(engine)() as session:
                _, token = create_key(session, name, role)
                session.commit()
        finally:
            engine.dispose()
        return token

    def _worker(self) -> subprocess.Popen[bytes]:
        self.workers_started += 1
        return self.procs.spawn(f"worker-{self.workers_started}",
                                [sys.executable, "-m", "beamtune_cli", "worker", "--queues", "machine,offline"],
                                env=self.env)

    def schedule(self, fire_after_s: float) -> dict[str, Any]:
        """One schedule on the simulated machine, due once at the first minute boundary after `fire_after_s`."""
        due = dt.datetime.now(dt.UTC) + dt.timedelta(seconds=fire_after_s)
        due = due.replace(second=0, microsecond=0) + dt.timedelta(minutes=1)
        body = {"name": "chaos", "machine": SIM, "cron": f"{due.minute} {due.hour} * * *", "algorithm": "naf2",
                "budget": TRAIN["budget"], "verify_episodes": 1, "warm_start": "none", "seed": self.seed}
        response = self.traffic.call(self.clients[0], "POST", "/schedules", json=body,
                                     headers={"X-API-Key": self.admin})
        created = response is not None and response.status_code == 201
        return {"cron": body["cron"], "due_at": due.isoformat(), "created": created,
                "answer": None if response is None or created else response.text[:300]}

    # -- the client --------------------------------------------------------------------------------------
    def client_loop(self, until_t: float) -> None:
        rng = random.Random(self.seed + 1)
        turn = 0
        while not self.stop_client.is_set() and time.monotonic() < until_t and turn < 100_000:
            turn += 1
            client = self.clients[turn % 2]
            self._poll_some(client, 4)
            machine = MACHINES[turn % 2]
            with self.tracked_lock:
                active = sum(1 for r in self.tracked.values() if r["machine"] == machine and r["status"] in ACTIVE)
                policies = [r["policy"] for r in self.tracked.values() if r["machine"] == machine and r["policy"]]
            if active < MAX_ACTIVE_PER_MACHINE:
                roll = rng.random()
                if roll < 0.5:
                    body: dict[str, Any] = {"kind": "correct", "machine": machine, **CORRECT, "seed": turn}
                elif roll < 0.8 or not policies:
                    body = {"kind": "train", "machine": machine, **TRAIN, "seed": turn}
                else:
                    body = {"kind": "verify", "machine": machine, "policy": rng.choice(policies),
                            "budget": VERIFY_EPISODES, "seed": turn}
                response = self.traffic.call(client, "POST", "/runs", json=body)
                if response is not None and response.status_code == 202:
                    with self.tracked_lock:
                        self.tracked[response.json()["id"]] = {"kind": body["kind"], "machine": machine,
                                                               "status": "queued", "policy": None}
            if turn % 5 == 0:
                self.traffic.call(client, "GET", "/health")
            self.stop_client.wait(rng.uniform(1.0, 2.5))

    def _poll_some(self, client: httpx.Client, n: int) -> None:
        with self.tracked_lock:
            active = [i for i, r in self.tracked.items() if r["status"] in ACTIVE]
        for run_id in active[:n]:
            response = self.traffic.call(client, "GET", f"/runs/{run_id}")
            if response is not None and response.status_code == 200:
                run = response.json()
                with self.tracked_lock:
                    self.tracked[run_id].update(status=run["status"], policy=run.get("result_policy_id"))

    def supervise(self, stop: threading.Event) -> None:
        """A worker that exits by itself is started again after a second, as compose's restart policy does
        (each one is a finding: counted, with the last line of its log). The scheduler is not: whether it
        stays alive is a target of its own."""
        while not stop.wait(1.0):
            with self.workers_lock:
                for proc in [w for w in self.workers if w.poll() is not None and w.pid not in self.killed]:
                    self.unprompted.append({"pid": proc.pid, "code": proc.returncode,
                                            "t_s": round(time.monotonic() - self.t_start, 1),
                                            "last_line": self.procs.last_error(proc)})
                    self.workers = [w for w in self.workers if w is not proc] + [self._worker()]
                    self.say(f"worker {proc.pid} exited by itself ({proc.returncode}); started another")

    # -- the faults ------------------------------------------------------------------------------------------
    def _busy_worker(self, timeout: float) -> tuple[subprocess.Popen[bytes], int, str] | None:
        """A live worker of ours with a running run: (its process, the run, the run's machine)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            with contextlib.suppress(psycopg.Error), psycopg.connect(
                    self.pg.dsn, connect_timeout=2) as conn:
                rows = conn.execute("SELECT id, machine, worker FROM runs WHERE status = 'running'").fetchall()
                by_pid = {p.pid: p for p in self.workers if p.poll() is None}
                busy = [(by_pid[pid], run_id, machine) for run_id, machine, worker in rows
                        if (pid := _pid_of(worker)) in by_pid]
                if busy:
                    return self.victims.choice(busy)
            time.sleep(0.5)
        return None

    def fault(self, kind: str) -> dict[str, Any]:
        t0 = time.monotonic()
        entry: dict[str, Any] = {"fault": kind}
        if kind in ("pause", "kill"):
            found = self._busy_worker(30)
            if found is None:
                entry["skipped"] = "no busy worker within 30 s"
            else:
                proc, run_id, machine = found
                entry.update(run=run_id, machine=machine, worker_pid=proc.pid)
                if kind == "pause":  # past the lease, so that the lock is lost while it sleeps
                    pause = self.lease_s + 2.0
                    os.kill(proc.pid, signal.SIGSTOP)
                    time.sleep(pause)
                    os.kill(proc.pid, signal.SIGCONT)
                    entry["paused_s"] = pause
                else:
                    with self.workers_lock:
                        self.killed.add(proc.pid)
                        Processes.kill(proc)
                        self.kills_by_machine[machine] += 1
                        self.workers = [w for w in self.workers if w is not proc] + [self._worker()]
        elif kind == "redis":
            self.redis.kill()
            down = self.rng.uniform(2.0, 4.0)
            time.sleep(down)
            self.redis.start()
            entry["down_s"] = round(down, 2)
        elif kind == "postgres":
            self.pg.stop()
            down = self.rng.uniform(3.0, 6.0)
            time.sleep(down)
            self.pg.start()
            entry["down_s"] = round(down, 2)
        elif kind == "storm":
            entry.update(self._resume_storm())
        t1 = time.monotonic()
        if kind in OUTAGES:
            self.outages.append((kind, t0, t1))
        entry.update(t_s=round(t0 - self.t_start, 1), took_s=round(t1 - t0, 1))
        self.fault_log.append(entry)
        self.say(f"fault {entry}")
        return entry

    def _resume_storm(self, rounds: int = 3, most: int = 8) -> dict[str, Any]:
        """Trainings cancelled, a correction queued on each machine, the trainings resumed: in quick turns,
        through both APIs (a resumed training is older than the correction queued before it)."""
        with self.tracked_lock:  # live trainings first (cancelled while queued, resumed behind newer runs)
            order = {"queued": 0, "running": 0, "paused": 0, "failed": 1, "cancelled": 1}
            trainings = sorted((i for i, r in self.tracked.items() if r["kind"] == "train"),
                               key=lambda i: (order.get(self.tracked[i]["status"], 2), -i))[:most]
        answers: dict[str, int] = {}

        def call(i: int, path: str, **kwargs: Any) -> httpx.Response | None:
            response = self.traffic.call(self.clients[i % 2], "POST", path, **kwargs)
            key = f"{path.rsplit('/', 1)[-1]} {None if response is None else response.status_code}"
            answers[key] = answers.get(key, 0) + 1
            return response

        for n in range(rounds):
            for i, run_id in enumerate(trainings):
                call(i + n, f"/runs/{run_id}/cancel")
            for i, machine in enumerate(MACHINES):
                body = {"kind": "correct", "machine": machine, **CORRECT, "seed": 10_000 + n}
                response = call(i + n, "/runs", json=body)
                if response is not None and response.status_code == 202:
                    with self.tracked_lock:
                        self.tracked[response.json()["id"]] = {"kind": "correct", "machine": machine,
                                                               "status": "queued", "policy": None}
            for i, run_id in enumerate(trainings):
                response = call(i + n, f"/runs/{run_id}/resume")
                if response is not None and response.status_code == 202:
                    with self.tracked_lock:
                        self.tracked[run_id]["status"] = "queued"
            time.sleep(0.2)
        return {"trainings": len(trainings), "rounds": rounds, "answers": dict(sorted(answers.items()))}

    def plan(self, window_s: float) -> list[tuple[float, str]]:
        """The seeded fault schedule: each fault at a time in the window's middle 80 %, in a seeded order."""
        kinds = list(self.faults)
        self.rng.shuffle(kinds)
        if not kinds:
            return []
        slot = 0.8 * window_s / len(kinds)
        return [(0.1 * window_s + slot * (i + self.rng.uniform(0.1, 0.6)), kind) for i, kind in enumerate(kinds)]

    # -- the soak ----------------------------------------------------------------------------------------
    def run(self) -> dict[str, Any]:
        window_s = self.minutes * 60.0
        self.start()
        self.t_start = time.monotonic()
        schedule = self.schedule(0.4 * window_s)
        monitor = Monitor(self.pg.dsn)
        monitor.start()
        client = threading.Thread(target=self.client_loop, args=(self.t_start + window_s,), name="chaos-client",
                                  daemon=True)
        client.start()
        supervisor_stop = threading.Event()
        supervisor = threading.Thread(target=self.supervise, args=(supervisor_stop,), name="chaos-supervisor",
                                      daemon=True)
        supervisor.start()
        try:
            for at, kind in self.plan(window_s):
                delay = self.t_start + at - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                self.fault(kind)
            time.sleep(max(0.0, self.t_start + window_s - time.monotonic()))
        finally:
            self.stop_client.set()
            client.join(30)
        self.say(f"window over; draining for at most {self.drain_s:g} s")
        drain_t0 = time.monotonic()
        drained = self._drain(self.drain_s)
        time.sleep(3.0)  # a woken, fenced-out job gets every chance to write
        supervisor_stop.set()
        supervisor.join(10)
        monitor.stop.set()
        monitor.join(10)
        t_end = time.monotonic()
        last_outage = max((t1 for _, _, t1 in self.outages), default=self.t_start)
        last_fault = max((self.t_start + f["t_s"] + f["took_s"] for f in self.fault_log), default=self.t_start)
        report: dict[str, Any] = {
            "window_s": window_s, "drain_s": round(t_end - drain_t0, 1), "drained": drained,
            "lease_s": self.lease_s, "service_timings": SERVICE_TIMINGS,
            "faults": self.fault_log, "schedule": schedule,
            "stalls_after_last_outage": {m: monitor.longest_stall(m, last_outage) for m in MACHINES},
            "stalls_after_last_fault": {m: monitor.longest_stall(m, last_fault) for m in MACHINES},
            "stalls_whole_soak": {m: monitor.longest_stall(m, self.t_start) for m in MACHINES},
            "measured_after_last_outage_s": round(t_end - last_outage, 1),
            "scheduler_alive_at_end": self.scheduler.poll() is None,
            "scheduler_exit": None if self.scheduler.poll() is None else {
                "code": self.scheduler.poll(), "last_line": self.procs.last_error(self.scheduler)},
            "workers": {"started": self.workers_started, "killed_by_the_soak": len(self.killed),
                        "exited_unprompted": self.unprompted,
                        "alive_at_end": sum(1 for w in self.workers if w.poll() is None)},
            "http": self.traffic.summary(self.outages, grace_s=2.0),
        }
        report.update(self._database_view(schedule))
        report["tango_log_vs_audit"] = self._machine_log_vs_audit()
        return report

    def _drain(self, bound_s: float) -> bool:
        deadline = time.monotonic() + bound_s
        while time.monotonic() < deadline:
            with contextlib.suppress(psycopg.Error), psycopg.connect(
                    self.pg.dsn, connect_timeout=2) as conn:
                left = conn.execute("SELECT count(*) FROM runs WHERE status = ANY(%s)", (list(ACTIVE),)).fetchone()
                if left is not None and left[0] == 0:
                    return True
            time.sleep(1.0)
        return False

    def _database_view(self, schedule: dict[str, Any]) -> dict[str, Any]:
        with psycopg.connect(self.pg.dsn, connect_timeout=5) as conn:
            runs = conn.execute("SELECT id, kind, machine, status, schedule_id FROM runs").fetchall()
            fired = conn.execute("SELECT last_fired_at FROM schedules WHERE name = 'chaos'").fetchone()
            errors = [e for (e,) in conn.execute("SELECT error FROM runs WHERE status = 'failed'").fetchall()]
        with self.tracked_lock:
            asked = {i: r for i, r in self.tracked.items()}
        corrections = [i for i, r in asked.items() if r["kind"] == "correct"]
        status_of = {i: s for i, _, _, s, _ in runs}
        statuses: dict[str, dict[str, int]] = {}
        for _, kind, machine, status, _ in runs:
            by = statuses.setdefault(f"{machine} {kind}", {})
            by[status] = by.get(status, 0) + 1
        unfinished = [i for i in corrections if status_of.get(i) not in FINISHED]
        return {
            "corrections": {"requested": len(corrections),
                            "finished": len(corrections) - len(unfinished), "unfinished_ids": unfinished[:50],
                            "by_status": _count(status_of.get(i, "missing") for i in corrections)},
            "runs_requested": _count(r["kind"] for r in asked.values()),
            "run_statuses_at_end": statuses,
            "failure_reasons": _count(re.sub(r"\d+", "N", (e or "none").splitlines()[0])[:120] for e in errors),
            "schedule_fired": fired is not None and fired[0] is not None,
            "schedule_runs": sum(1 for *_, s in runs if s is not None),
            "schedule_last_fired_at": None if fired is None or fired[0] is None else fired[0].isoformat(),
        }

    def _machine_log_vs_audit(self) -> dict[str, Any]:
        """The TANGO hardware's own write log against the audit rows of the TANGO machine, write by write."""
        machine_log = [(int(a), float(v)) for a, v in (line.split() for line in
                       (self.tango.write_log.read_text().splitlines() if self.tango.write_log.exists() else [])
                       if line)]
        groups: list[list[float]] = []
        for axis, value in machine_log:  # the adapter writes axes 0..3 in order; a kill can cut one short
            if axis == 0 or not groups:
                groups.append([])
            groups[-1].append(value)
        written = [tuple(g) for g in groups if len(g) == 4]
        with psycopg.connect(self.pg.dsn, connect_timeout=5) as conn:
            rows = conn.execute("SELECT new_raw, run_id FROM audit_events WHERE machine = %s AND event = 'write' "
                                "ORDER BY id", (TANGO,)).fetchall()
            kinds: dict[Any, str] = dict(conn.execute("SELECT id, kind FROM runs").fetchall())
        audited = [tuple(float(x) for x in (json.loads(r[0]) if isinstance(r[0], str) else r[0])) for r in rows]
        missing, unmatched, matched = _match_in_order(written, audited)

        def neighbours(i: int) -> dict[str, Any]:
            """The runs whose audited writes came just before and just after an unaudited one."""
            before = max((j for w, j in matched.items() if w < i), default=None)
            after = min((j for w, j in matched.items() if w > i), default=None)
            run_before = None if before is None else rows[before][1]
            run_after = None if after is None else rows[after][1]
            return {"machine_write": i, "values": list(written[i]),
                    "repeats_the_previous_write": i > 0 and written[i] == written[i - 1],
                    "run_before": run_before, "kind_before": kinds.get(run_before),
                    "run_after": run_after, "kind_after": kinds.get(run_after)}

        kills = self.kills_by_machine[TANGO]
        partial = len(groups) - len(written)
        return {"machine_axis_writes": len(machine_log), "machine_writes": len(written),
                "machine_partial_writes": partial, "audited_writes": len(audited),
                "machine_writes_not_audited": len(missing), "audit_rows_not_in_machine_log": unmatched,
                "machine_writes_not_audited_repeating_the_previous": sum(
                    1 for i in missing if i > 0 and written[i] == written[i - 1]),
                "kills_of_tango_runs": kills, "not_audited": [neighbours(i) for i in missing[:20]],
                "equal_except_cut_by_kill": unmatched == 0 and len(missing) + partial <= kills}


def _healthy(client: httpx.Client) -> bool:
    return client.get("/health").status_code == 200


def _pid_of(worker: str | None) -> int | None:
    """The process id in a run's worker name (host:pid:thread)."""
    parts = (worker or "").split(":")
    return int(parts[1]) if len(parts) >= 2 and parts[1].isdigit() else None


def _count(items: Iterator[str] | Any) -> dict[str, int]:
    out: dict[str, int] = {}
    for item in items:
        out[str(item)] = out.get(str(item), 0) + 1
    return dict(sorted(out.items()))


def _match_in_order(written: list[tuple[float, ...]], audited: list[tuple[float, ...]]
                    ) -> tuple[list[int], int, dict[int, int]]:
    """Machine writes the audit log lacks (audit rows matched in the machine's order), the number of audit
    rows left unmatched (each one a write the machine never saw: never expected), and machine write -> row."""
    missing, matched, j = [], {}, 0
    for i, write in enumerate(written):
        if j < len(audited) and np.allclose(write, audited[j], atol=0.5):
            matched[i] = j
            j += 1
        else:
            missing.append(i)
    return missing, len(audited) - j, matched


def targets(report: dict[str, Any]) -> dict[str, bool]:
    """The soak's targets, each true or false (a false one is the finding, not an error of the soak)."""
    corrections = report["corrections"]
    return {
        "all_corrections_finished": corrections["finished"] == corrections["requested"],
        "no_stall_of_a_lease_after_last_outage": all(
            s["longest_s"] < report["lease_s"] for s in report["stalls_after_last_outage"].values()),
        "scheduler_alive_at_end": report["scheduler_alive_at_end"],
        "schedule_fired": report["schedule_fired"],
        "tango_log_equals_audit_except_kills": report["tango_log_vs_audit"]["equal_except_cut_by_kill"],
        "no_5xx_other_than_503_during_outage": report["http"]["5xx_other_than_503_during_outage"] == 0,
        "queue_drained": report["drained"],
        "no_worker_exited_unprompted": report["workers"]["exited_unprompted"] == [],
    }


def run(minutes: float, seed: int = 0, faults: tuple[str, ...] = FAULTS, drain_s: float = 90.0,
        command: str | None = None, keep: Path | None = None,
        log: Callable[[str], None] = lambda line: print(line, file=sys.stderr, flush=True)) -> dict[str, Any]:
    """The whole soak; returns the report (targets under `met`). `keep`: copy the logs there."""
    folder = Path(tempfile.mkdtemp(prefix="beamtune-chaos-"))
    soak = Soak(minutes, seed, faults, drain_s, folder, log)
    report: dict[str, Any] = {
        "command": command or f"beamtune bench chaos --minutes {minutes:g} --seed {seed} --faults "
                              f"{','.join(faults)} --drain {drain_s:g}",
        "seed": seed, "minutes": minutes, "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "git_commit": git_commit(), "load_avg_before": os.getloadavg(),
        "started_at": dt.datetime.now(dt.UTC).isoformat(timespec="seconds"),
    }
    try:
        report.update(soak.run())
        report["met"] = targets(report)
    except Exception as exc:  # the soak itself could not go on: say so in the report, after the cleanup
        report["error"] = f"{type(exc).__name__}: {exc}"
    finally:
        for client in getattr(soak, "clients", []):
            client.close()
        soak.procs.kill_all()
        report["load_avg_after"] = os.getloadavg()
        report["processes"] = {"started": len(soak.procs.started), "pids": [p.pid for p in soak.procs.started],
                               "left_running": soak.procs.left_running()}
        if keep is not None:
            shutil.copytree(folder / "logs", keep, dirs_exist_ok=True)
            with contextlib.suppress(OSError):
                shutil.copy(soak.tango.write_log, keep / "tango_writes.log")
        shutil.rmtree(folder, ignore_errors=True)
    return report


def parse_faults(text: str) -> tuple[str, ...]:
    kinds = tuple(k.strip() for k in text.split(",") if k.strip())
    unknown = sorted(set(kinds) - set(FAULTS))
    if unknown:
        raise ValueError(f"unknown fault(s) {', '.join(unknown)}; choose from {', '.join(sorted(set(FAULTS)))}")
    return kinds


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description="chaos soak of the deployed service (prints or writes JSON)")
    parser.add_argument("--minutes", type=float, default=10.0, help="length of the fault window")
    parser.add_argument("--seed", type=int, default=0, help="seed of the fault schedule and the client")
    parser.add_argument("--faults", default=",".join(FAULTS), help="comma-separated, repeatable kinds")
    parser.add_argument("--drain", type=float, default=90.0, help="longest wait for the queue to drain, s")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args(argv)
    report = run(args.minutes, args.seed, parse_faults(args.faults), args.drain,
                 command="python -m benchmarks.chaos " + " ".join(argv if argv is not None else sys.argv[1:]))
    text = json.dumps(report, indent=1, default=str)
    if args.json:
        args.json.write_text(text + "\n")
    else:
        print(text)


if __name__ == "__main__":
    main()
