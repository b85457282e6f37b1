"""How fast the API answers while its database's processes are stopped (the target: every route within 2 s,
saying what is wrong), and how fast it is back once they run again.

    python -m benchmarks.db_outage --json benchmarks/results/db_outage.json

A private PostgreSQL cluster (initdb and pg_ctl in a scratch directory, on a free port; as root the
cluster runs as the `postgres` user) serves a `beamtune serve` this script starts, with an operator key.
After a warm-up, every PostgreSQL process is sent SIGSTOP: the sockets stay open and the kernel keeps
accepting connections and data, but nothing answers (a frozen VM, a server paused by a debugger). Each
of /health, /metrics, GET /api/v1/runs and POST /api/v1/datasets is asked at once, all four together,
twice: right after the stop and 3 s into it. Then SIGCONT, and the time until /health says ok and every
route answers as before. With `--baseline` the same again with the client-side deadline off
(BEAMTUNE_DB_DEADLINE_S=0): the connect, pool and statement timeouts alone, each request given up on
by the client after `--client-timeout-s`. The machine is shared: the CPU model, load average and commit
are recorded with the figures.
"""

from __future__ import annotations

import argparse
import contextlib
import itertools
import json
import os
import platform
import pwd
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import httpx
import psutil
import psycopg

from benchmarks.machine_facts import cpu_model, free_port, git_commit

ROOT = Path(__file__).resolve().parents[1]
TARGET_S = 2.0
CSV = b"obs_0,action_0,reward,next_obs_0,terminated,truncated\n0.5,0.1,-0.2,0.6,0,0\n"


def pg_bin(name: str) -> str | None:
    """A PostgreSQL server binary: on PATH, or in Debian's versioned directory."""
    found = shutil.which(name)
    if found:
        return found
    candidates = sorted(Path("/usr/lib/postgresql").glob(f"*/bin/{name}"))
    return str(candidates[-1]) if candidates else None


class PrivatePostgres:
    """A PostgreSQL cluster of the caller's own, in a scratch directory on a free port, whose processes can be
    stopped and continued. initdb refuses to run as root: as root, the cluster belongs to `postgres`."""

    def __init__(self) -> None:
        initdb, pg_ctl = pg_bin("initdb"), pg_bin("pg_ctl")
        if initdb is None or pg_ctl is None:
            raise RuntimeError("needs PostgreSQL's initdb and pg_ctl")
        self.initdb, self.pg_ctl = initdb, pg_ctl
        self.user = "postgres" if os.geteuid() == 0 else None
        self.dir = Path(tempfile.mkdtemp(prefix="beamtune-pg-"))
        self.data = self.dir / "data"
        self.port = free_port()
        self.url = f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/beamtune"
        self.admin = f"postgresql://postgres@127.0.0.1:{self.port}/postgres"
        self.stopped: list[psutil.Process] = []

    def _run(self, *args: str) -> None:
        out = subprocess.run(args, user=self.user, cwd=self.dir, capture_output=True, text=True, timeout=120)
        if out.returncode != 0:
            raise RuntimeError(f"{' '.join(args[:2])} failed: {(out.stderr or out.stdout).strip()[-500:]}")

    def start(self) -> PrivatePostgres:
        if self.user is not None:
            entry = pwd.getpwnam(self.user)
            os.chown(self.dir, entry.pw_uid, entry.pw_gid)
        self._run(self.initdb, "-D", str(self.data), "-U", "postgres", "--auth=trust", "-E", "UTF8", "--no-sync")
        options = (f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off "
                   "-c synchronous_commit=off -c full_page_writes=off")
        self._run(self.pg_ctl, "-D", str(self.data), "-o", options, "-l", str(self.dir / "log"), "-w", "start")
        with psycopg.connect(self.admin, autocommit=True) as conn:
            conn.execute("CREATE DATABASE beamtune")
        return self

    def postmaster(self) -> psutil.Process:
        return psutil.Process(int((self.data / "postmaster.pid").read_text().split()[0]))

    def stop_processes(self) -> int:
        """SIGSTOP the postmaster (so that it forks no more), then every child; returns how many."""
        postmaster = self.postmaster()
        postmaster.send_signal(signal.SIGSTOP)
        self.stopped = [postmaster]
        for child in postmaster.children(recursive=True):
            with contextlib.suppress(psutil.NoSuchProcess):
                child.send_signal(signal.SIGSTOP)
                self.stopped.append(child)
        return len(self.stopped)

    def continue_processes(self) -> None:
        for process in self.stopped:
            with contextlib.suppress(psutil.NoSuchProcess):
                process.send_signal(signal.SIGCONT)
        self.stopped = []

    def close(self) -> None:
        self.continue_processes()
        with contextlib.suppress(Exception):
            self._run(self.pg_ctl, "-D", str(self.data), "-m", "immediate", "-w", "stop")
        shutil.rmtree(self.dir, ignore_errors=True)


class Served:
    """`beamtune serve` on `url` (embedded jobs, keys on), started in a scratch directory."""

    def __init__(self, url: str, extra_env: dict[str, str] | None = None) -> None:
        from service import auth
        from service.db import migrate
        from service.db.engine import make_engine, make_sessionmaker

        migrate.upgrade(url)
        engine = make_engine(url)
        with make_sessionmaker(engine)() as session:
            _, self.key = auth.create_key(session, f"outage-{time.monotonic_ns()}", "operator")
        engine.dispose()
        self.uploads = itertools.count(1)  # dataset names are unique: each upload its own
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.tmp = tempfile.mkdtemp(prefix="beamtune-serve-")
        env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
        env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, OMP_NUM_THREADS="1", **(extra_env or {}))
        self.log = open(Path(self.tmp) / "serve.log", "wb")  # noqa: SIM115 (closed in close())
        self.proc = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "serve", "--port", str(self.port)],
                                     env=env, cwd=self.tmp, stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 120
        while True:
            with contextlib.suppress(httpx.HTTPError):
                if httpx.get(f"{self.base}/health", timeout=2).status_code == 200:
                    break
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"beamtune serve did not start: {Path(self.tmp, 'serve.log').read_text()[-800:]}")
            time.sleep(0.2)

    def ask(self, route: str, timeout_s: float) -> dict[str, Any]:
        """One route's answer: status, time, the reason it gave (or that none came within `timeout_s`)."""
        headers = {"X-API-Key": self.key}
        t0 = time.perf_counter()
        try:
            if route == "POST /api/v1/datasets":
                r = httpx.post(f"{self.base}/api/v1/datasets", headers=headers, timeout=timeout_s,
                               files={"file": (self.upload_name(next(self.uploads)), CSV)})
            else:
                r = httpx.get(f"{self.base}{route.split(' ', 1)[1]}", headers=headers, timeout=timeout_s)
        except httpx.TimeoutException:
            return {"route": route, "status": None, "answer_s": round(time.perf_counter() - t0, 3),
                    "said": f"no answer within {timeout_s:g} s"}
        answer_s = round(time.perf_counter() - t0, 3)
        return {"route": route, "status": r.status_code, "answer_s": answer_s, "said": said(route, r)}

    def upload_name(self, n: int) -> str:
        """The name of this server's n-th upload (unique per server: runs share the cluster's database)."""
        return f"outage-{self.port}-{n}.csv"

    def close(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(10)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait(10)
        self.log.close()
        shutil.rmtree(self.tmp, ignore_errors=True)


ROUTES = ("GET /health", "GET /metrics", "GET /api/v1/runs", "POST /api/v1/datasets")


def said(route: str, r: httpx.Response) -> str:
    """What an answer says about the database, in one line."""
    if route == "GET /metrics" and r.status_code == 200:
        up = next((line for line in r.text.splitlines() if line.startswith('beamtune_up{component="database"}')), "")
        return up or "no beamtune_up line"
    try:
        body = r.json()
    except ValueError:
        return r.text[:200]
    if route == "GET /health":
        return json.dumps({"status": body.get("status"), "database": body.get("database")})[:300]
    detail = body.get("detail") if isinstance(body, dict) else None
    return str(detail)[:300] if detail is not None else f"{type(body).__name__} answer"


def ask_all(served: Served, timeout_s: float) -> list[dict[str, Any]]:
    with ThreadPoolExecutor(len(ROUTES)) as pool:
        return list(pool.map(lambda route: served.ask(route, timeout_s), ROUTES))


def _until(condition: Callable[[], bool], timeout_s: float) -> float | None:
    t0 = time.perf_counter()
    while time.perf_counter() - t0 < timeout_s:
        with contextlib.suppress(httpx.HTTPError):
            if condition():
                return round(time.perf_counter() - t0, 3)
        time.sleep(0.05)
    return None


def outage(pg: PrivatePostgres, deadline_on: bool, client_timeout_s: float) -> dict[str, Any]:
    """One served API through one stop of the database's processes."""
    served = Served(pg.url, None if deadline_on else {"BEAMTUNE_DB_DEADLINE_S": "0"})
    try:
        warm = ask_all(served, client_timeout_s)
        stopped = pg.stop_processes()
        at_stop = ask_all(served, client_timeout_s)
        time.sleep(max(0.0, 3.0 - max(r["answer_s"] for r in at_stop)))
        into = ask_all(served, client_timeout_s)
        pg.continue_processes()
        health_ok_s = _until(lambda: httpx.get(f"{served.base}/health", timeout=5).json()["status"] == "ok", 60)
        after = ask_all(served, 30)
        return {"deadline": "on" if deadline_on else "off (BEAMTUNE_DB_DEADLINE_S=0)",
                "processes_stopped": stopped, "warm": warm, "right_after_stop": at_stop, "three_s_into_stop": into,
                "health_ok_after_continue_s": health_ok_s, "after_continue": after,
                "slowest_during_stop_s": max(r["answer_s"] for r in at_stop + into)}
    finally:
        pg.continue_processes()
        served.close()


def run(baseline: bool, client_timeout_s: float) -> dict[str, Any]:
    load_before = list(os.getloadavg())
    pg = PrivatePostgres().start()
    try:
        results = [outage(pg, True, client_timeout_s)]
        if baseline:
            results.append(outage(pg, False, client_timeout_s))
    finally:
        pg.close()
    on = results[0]
    during = on["right_after_stop"] + on["three_s_into_stop"]
    met = on["slowest_during_stop_s"] < TARGET_S and all(r["status"] is not None for r in during)
    return {
        "command": "python -m benchmarks.db_outage" + (" --baseline" if baseline else "")
                   + f" --client-timeout-s {client_timeout_s:g}",
        "commit": git_commit(), "cpu_model": cpu_model(), "cpu_count": os.cpu_count(),
        "python": platform.python_version(), "load_avg_before": load_before, "load_avg_after": list(os.getloadavg()),
        "target_s": TARGET_S, "results": results, "met": met,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--baseline", action=argparse.BooleanOptionalAction, default=True,
                        help="also run with the client-side deadline off")
    parser.add_argument("--client-timeout-s", type=float, default=10.0, help="how long the client waits")
    parser.add_argument("--json", type=Path, default=None, help="write the report here")
    args = parser.parse_args()
    report = run(args.baseline, args.client_timeout_s)
    for result in report["results"]:
        print(f"deadline {result['deadline']}: {result['processes_stopped']} processes stopped")
        for phase in ("right_after_stop", "three_s_into_stop", "after_continue"):
            for r in result[phase]:
                print(f"  {phase:18s} {r['route']:24s} {r['status']!s:5s} {r['answer_s']:7.3f} s  {r['said'][:90]}")
        print(f"  /health ok {result['health_ok_after_continue_s']} s after SIGCONT")
    print(f"target met: {report['met']}; load average before {report['load_avg_before']}, "
          f"after {report['load_avg_after']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
