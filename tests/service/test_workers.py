"""The service as deployed: a uvicorn API, real `rq` worker processes, PostgreSQL and Redis (DB 5).

Every test talks HTTP to the API; workers are `beamtune worker` subprocesses (SimpleWorker:
the job runs in the worker process, so kill -9 of the worker kills the job). Where a test needs a
policy that verifies at 100 % after 100 steps, a step delay (cancel and kill windows) or a knob that
makes a re-training worse, it uses the test agent `quadfit` (tests/service/toy_agent.py): no real
agent offers those within a test's budget. The real agents' service paths are in test_agents_service.
"""

from __future__ import annotations

import contextlib
import datetime as dt
import itertools
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
import redis
from sqlalchemy import select, update

from service.db.engine import make_engine, make_sessionmaker
from service.db.models import FINISHED_STATUSES, AuditEvent, Episode, Policy, Schedule
from service.runs.dispatch import RQDispatcher
from service.scheduler import Scheduler
from service.settings import Settings
from tests.service import toy_agent
from tests.service.conftest import REDIS_URL
from tests.service.test_store import FERMI

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out

toy_agent.register()
ROOT = Path(__file__).resolve().parents[2]
API = "/api/v1"
FINISHED = tuple(FINISHED_STATUSES)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


_STACKS = itertools.count()
STARTUP_S = 120.0  # an API and three workers importing torch on 2 busy cores can take a minute


class Stack:
    def __init__(self, db_url: str, tmp: Path, redis_url: str = REDIS_URL, workers: int = 2,
                 env: dict[str, str] | None = None) -> None:
        # a queue prefix of its own: a stack that outlived its test can never take another test's jobs
        self.prefix = f"bt-test-{os.getpid()}-{next(_STACKS)}"
        self.redis_url = redis_url
        self.env = {
            **os.environ, "PYTHONPATH": str(ROOT), "BEAMTUNE_DATABASE_URL": db_url, "BEAMTUNE_REDIS_URL": redis_url,
            "BEAMTUNE_QUEUE_PREFIX": self.prefix, "BEAMTUNE_HEARTBEAT_S": "0.5", "BEAMTUNE_STALE_AFTER_S": "3",
            "BEAMTUNE_LOCK_LEASE_S": "3", "OMP_NUM_THREADS": "1",
            # the API's database deadline (1.5 s by default) is not what these tests are about: a shared
            # PostgreSQL on a loaded test machine may take that long to answer (tests/service/test_db_deadline.py
            # tests the deadline on a cluster of its own)
            "BEAMTUNE_DB_DEADLINE_S": "10", **(env or {}),
        }
        self.settings = Settings(database_url=db_url, redis_url=redis_url, queue_prefix=self.prefix,
                                 stale_after_s=3, heartbeat_s=0.5, lock_lease_s=3)
        self.tmp = tmp
        self.port = _free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.procs: list[subprocess.Popen[bytes]] = []
        self.api = self._spawn("api", "serve", str(self.port))
        self.workers = [self.start_worker() for _ in range(workers)]
        self.http = httpx.Client(base_url=self.url + API, timeout=30)
        deadline = time.monotonic() + STARTUP_S
        while time.monotonic() < deadline:
            try:
                if len(self.http.get("/health").json()["workers"]) >= workers:
                    break
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        else:
            self.close()  # the caller never gets the stack to close: its processes must not outlive the test
            raise RuntimeError(f"service did not start within {STARTUP_S:g} s; see {tmp}")

    def _spawn(self, label: str, *args: str) -> subprocess.Popen[bytes]:
        log = (self.tmp / f"{label}-{len(self.procs)}.log").open("wb")
        proc = subprocess.Popen([sys.executable, "-m", "tests.service.toy_cli", *args], cwd=ROOT, env=self.env,
                                stdout=log, stderr=subprocess.STDOUT)
        self.procs.append(proc)
        return proc

    def start_worker(self) -> subprocess.Popen[bytes]:
        return self._spawn("worker", "worker", "machine,offline")

    def start_api(self) -> httpx.Client:
        """Another API process on the same database and Redis, as a scaled-out deployment runs them."""
        port = _free_port()
        self._spawn("api", "serve", str(port))
        client = httpx.Client(base_url=f"http://127.0.0.1:{port}{API}", timeout=30)
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            with contextlib.suppress(httpx.HTTPError):
                if client.get("/health").status_code == 200:
                    return client
            time.sleep(0.2)
        raise RuntimeError(f"the second API did not start; see {self.tmp}")

    def close(self) -> None:
        for proc in self.procs:  # idle workers have nothing to finish: kill them; let the API shut down
            if proc.poll() is None:
                proc.send_signal(signal.SIGTERM if proc is self.api else signal.SIGKILL)
        for proc in self.procs:
            try:
                proc.wait(5)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        client = redis.Redis.from_url(self.redis_url, socket_timeout=2)
        with contextlib.suppress(redis.exceptions.ConnectionError):  # a test's own Redis may be gone already
            for key in client.scan_iter(f"*{self.prefix}*"):
                client.delete(key)
            for member in client.smembers("rq:workers"):  # type: ignore[union-attr]
                if self.prefix in member.decode():
                    client.srem("rq:workers", member)

    # HTTP helpers
    def post(self, path: str, **kwargs: Any) -> httpx.Response:
        return self.http.post(path, **kwargs)

    def run(self, run_id: int) -> dict[str, Any]:
        result: dict[str, Any] = self.http.get(f"/runs/{run_id}").json()
        return result

    def wait(self, run_id: int, timeout: float = 60, until: tuple[str, ...] = FINISHED) -> dict[str, Any]:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            run = self.run(run_id)
            if run["status"] in until:
                return run
            time.sleep(0.1)
        raise AssertionError(f"run {run_id} still {run['status']} after {timeout}s: {run}")

    def active_policy(self, machine: str) -> int | None:
        machines = {m["name"]: m for m in self.http.get("/machines").json()}
        active: int | None = machines[machine]["active_policy"]
        return active

    def transitions(self, run_id: int) -> int:
        total: int = self.http.get(f"/runs/{run_id}/transitions", params={"limit": 1}).json()["total"]
        return total

    def train(self, budget: int, **params: Any) -> int:
        """A training without the closing verification: these tests count its steps exactly."""
        r = self.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit",
                                     "budget": budget, "params": params, "seed": 0, "checkpoint_every": 20,
                                     "verify_episodes": 0})
        assert r.status_code == 202, r.text
        run_id: int = r.json()["id"]
        return run_id


@pytest.fixture(scope="module")
def stack(pg_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    from tests.service.conftest import _truncate

    engine = make_engine(pg_url)
    _truncate(engine)
    engine.dispose()
    s = Stack(pg_url, tmp_path_factory.mktemp("stack"))
    yield s
    s.close()


def test_end_to_end_train_verify_promote_correct(stack: Stack) -> None:
    train = stack.wait(stack.train(100))
    assert train["status"] == "succeeded", train
    assert stack.transitions(train["id"]) == 100
    policy = train["result_policy_id"]
    r = stack.post("/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": policy, "budget": 20})
    verify = stack.wait(r.json()["id"])  # 20 confirmed episodes: verified, promotion needs no force
    assert verify["status"] == "succeeded" and verify["metrics"]["success_rate"] == 1.0, verify
    episodes = stack.http.get(f"/runs/{verify['id']}/episodes").json()["items"]
    assert stack.transitions(verify["id"]) == sum(e["length"] for e in episodes)
    assert stack.post("/machines/fermi-sim/active-policy", json={"policy": policy}).status_code == 200
    r = stack.post("/machines/fermi-sim/correct", params={"wait": 60}, json={"max_steps": 20, "seed": 7})
    assert r.status_code == 200, r.text
    result = r.json()
    assert result["success"] and result["final_intensity"] > 0.95
    assert stack.transitions(result["run"]["id"]) == result["steps"]
    from service.client import correct_via_api

    via_client = correct_via_api(stack.url, "fermi-sim", optimizer="cobyla", max_steps=150, seed=3)
    assert via_client["success"] is True and set(via_client) >= {"success", "steps", "initial_intensity",
                                                                 "final_intensity"}
    assert stack.transitions(via_client["run_id"]) == via_client["steps"]
    # every write of every run is in the audit log
    sessions = make_sessionmaker(make_engine(stack.settings.database_url))
    with sessions() as s:
        for run_id in (train["id"], verify["id"], result["run"]["id"]):
            writes = s.scalars(select(AuditEvent.id).where(AuditEvent.run_id == run_id)).all()
            assert len(writes) >= stack.transitions(run_id)


def test_machine_jobs_never_interleave_and_busy_correct_is_409(stack: Stack) -> None:
    first, second = stack.train(40, step_delay_s=0.02), stack.train(40, step_delay_s=0.02)
    stack.wait(first, until=("running",))
    r = stack.post("/machines/fermi-sim/correct", json={"max_steps": 5})  # busy: 409 unless queue=true
    assert r.status_code == 409 and f"busy: run {first} (train quadfit, " in r.json()["detail"], r.text
    # the second waits in the machine's line, not in a worker: no worker holds a run it cannot start
    assert stack.run(second)["status"] == "queued" and stack.run(second)["worker"] is None
    assert stack.wait(first)["status"] == "succeeded"
    assert stack.wait(second)["status"] == "succeeded"
    sessions = make_sessionmaker(make_engine(stack.settings.database_url))
    with sessions() as s:
        order = s.scalars(
            select(AuditEvent.run_id).where(AuditEvent.run_id.in_([first, second])).order_by(AuditEvent.id)
        ).all()
    switches = sum(1 for a, b in itertools.pairwise(order) if a != b)
    assert switches == 1 and order[0] == first, "writes of the two machine jobs interleaved (or ran out of order)"


def test_a_correction_preempts_a_training_across_workers(stack: Stack) -> None:
    """The deployed path of pre-emption: the training (one worker) gives up the Redis lock and the fencing
    token at its next step, the correction (the other worker) runs, the training takes both back."""
    train = stack.train(200, step_delay_s=0.01)
    deadline = time.monotonic() + 30
    while stack.transitions(train) < 20:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    r = stack.post("/machines/fermi-sim/correct", params={"preempt": "true"},
                   json={"optimizer": "cobyla", "max_steps": 30, "seed": 1})
    assert r.status_code == 202, r.text
    correction = stack.wait(r.json()["run"]["id"])
    assert correction["status"] in ("succeeded", "not_reached"), correction
    done = stack.wait(train)
    assert done["status"] == "succeeded" and done["progress"]["preemptions"] == 1, done
    assert stack.transitions(train) == 200 and done["worker"] != correction["worker"]
    sessions = make_sessionmaker(make_engine(stack.settings.database_url))
    with sessions() as s:
        order = s.scalars(select(AuditEvent.run_id).where(AuditEvent.run_id.in_([train, correction["id"]]))
                          .order_by(AuditEvent.id)).all()
    assert [run for run, _ in itertools.groupby(order)] == [train, correction["id"], train]


def test_offline_jobs_run_in_parallel_on_two_workers(stack: Stack) -> None:
    with FERMI.open("rb") as f:
        dataset = stack.post("/datasets", files={"file": (FERMI.name, f)}, data={"name": "fermi-offline"}).json()
    runs = []
    for _ in range(2):
        # NAF2 (the real agent): 1500 gradient steps on the 2020 buffer take a few seconds on each worker
        r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": 1500,
                                      "dataset": dataset["id"], "seed": 0})
        runs.append(r.json()["id"])
    done = [stack.wait(run_id) for run_id in runs]
    assert all(d["status"] == "not_verified" for d in done), [(d["status"], d["error"]) for d in done]
    (a, b) = [(dt.datetime.fromisoformat(d["started_at"]), dt.datetime.fromisoformat(d["finished_at"])) for d in done]
    assert a[0] < b[1] and b[0] < a[1], f"offline runs did not overlap: {a} {b}"
    assert done[0]["worker"] != done[1]["worker"]
    assert all(stack.transitions(d["id"]) == 0 for d in done)


def test_cancel_kill_and_resume(stack: Stack) -> None:
    # cancel: stops within a step, keeps what was recorded
    run_id = stack.train(2000, step_delay_s=0.01)
    stack.wait(run_id, until=("running",))
    while stack.transitions(run_id) < 10:
        time.sleep(0.05)
    assert stack.post(f"/runs/{run_id}/cancel").status_code == 202
    cancelled = stack.wait(run_id, timeout=15)
    assert cancelled["status"] == "cancelled"
    # where the cancel left the machine: on_abort's restore took it back to the run's start
    machine_run = cancelled["metrics"]["safety"]["run"]
    assert machine_run["aborted_with"] == "restore_start" and machine_run["restore_error"] is None, machine_run
    assert machine_run["restored_to"] == machine_run["start_setting"], machine_run
    kept = stack.transitions(run_id)
    time.sleep(0.5)
    assert stack.transitions(run_id) == kept

    # kill -9 the worker driving a training: the run is failed with a reason, its data kept, then resumed
    budget = 150
    run_id = stack.train(budget, step_delay_s=0.03)
    running = stack.wait(run_id, until=("running",))
    while stack.transitions(run_id) < 45:
        time.sleep(0.05)
    pid = int(running["worker"].split(":")[1])
    victim = next(p for p in stack.procs if p.pid == pid)
    os.kill(pid, signal.SIGKILL)
    victim.wait(10)
    failed = stack.wait(run_id, timeout=20)
    assert failed["status"] == "failed" and "heartbeat" in failed["error"], failed
    kept = stack.transitions(run_id)
    assert kept >= 45
    policies = stack.http.get("/policies", params={"kind": "checkpoint"}).json()["items"]
    assert any(p["run_id"] == run_id for p in policies)
    stack.start_worker()
    assert stack.post(f"/runs/{run_id}/resume").status_code == 202
    resumed = stack.wait(run_id, timeout=60)
    assert resumed["status"] == "succeeded", resumed
    assert resumed["attempts"] == 2 and resumed["progress"]["steps"] == budget
    assert stack.transitions(run_id) == budget  # nothing recorded twice, nothing lost
    with make_sessionmaker(make_engine(stack.settings.database_url))() as s:
        assert s.scalars(select(Episode.id).where(Episode.run_id == run_id)).first() is not None


def test_schedule_fires_and_promotes_only_a_better_policy(stack: Stack) -> None:
    sessions = make_sessionmaker(make_engine(stack.settings.database_url))
    scheduler = Scheduler(sessions, RQDispatcher(stack.settings), stack.settings)
    base = {"machine": "fermi-sim", "cron": "0 2 * * *", "algorithm": "quadfit", "budget": 40, "verify_episodes": 20,
            "seed": 0}  # seeded: unseeded, the 40-step quadfit verified at 0.1-0.3 in 6 of 7 runs on 18 Dec
    good = stack.post("/schedules", json={**base, "name": "nightly-good"}).json()
    bad = stack.post("/schedules", json={**base, "name": "nightly-bad", "enabled": False,
                                         "params": {"target_offset": 0.3}}).json()
    assert stack.post("/schedules", json={**base, "name": "x", "params": {"bogus": 1}}).status_code == 422
    assert [s["name"] for s in stack.http.get("/schedules").json()] == ["nightly-good", "nightly-bad"]
    due = dt.datetime.fromisoformat(good["next_due_at"])
    assert scheduler.tick(due - dt.timedelta(seconds=1))["fired"] == []

    def drive(now: dt.datetime) -> dict[str, Any]:
        fired = scheduler.tick(now)["fired"]
        assert len(fired) == 1
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            decided = scheduler.tick(now)["decided"]
            if decided:
                promotion: dict[str, Any] = stack.run(decided[0])["metrics"]["promotion"]
                return promotion
            time.sleep(0.2)
        raise AssertionError("pipeline did not finish")

    # no incumbent: a policy that an earlier test of this stack promoted would be one, and the paired rule
    # (rightly) does not promote an equally good candidate over it
    with sessions() as s:
        s.execute(update(Policy).where(Policy.machine == "fermi-sim").values(active=False))
        s.commit()
    active_before = stack.active_policy("fermi-sim")
    assert active_before is None
    first = drive(due)
    assert first["promoted"], first
    active = stack.active_policy("fermi-sim")
    assert active == first["policy_id"] != active_before
    with sessions() as s:
        s.get_one(Schedule, good["id"]).enabled = False
        s.get_one(Schedule, bad["id"]).enabled = True
        s.commit()
    later = due + dt.timedelta(days=1, minutes=1)
    second = drive(later)
    assert not second["promoted"] and "not verified" in second["reason"], second
    # it stopped at the first episode that made 20 confirmed of 20 out of reach, and the incumbent was not
    # verified at all (the candidate could not be promoted whatever it did)
    assert list(second["verification_runs"]) == ["candidate"] and second["old"] is None, second
    stopped = stack.run(second["verification_runs"]["candidate"])["metrics"]
    assert stopped["n_episodes"] < 20 and "1 without a confirmed success" in stopped["stopped_early"], stopped
    assert stack.active_policy("fermi-sim") == active
    assert stack.http.delete(f"/schedules/{bad['id']}").status_code == 204


def test_naf2_end_to_end_online_and_offline(stack: Stack) -> None:
    """NAF2 through the deployed service: online training on fermi-sim, verification, promotion,
    a correction, then offline training on the shared FERMI buffers (export equals import)."""
    small = {"hidden_sizes": [32, 32], "gradient_steps": 2, "batch_size": 32, "warmup_steps": 20}
    r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": 40,
                                  "params": small, "seed": 0, "checkpoint_every": 20, "verify_episodes": 0})
    assert r.status_code == 202, r.text
    train = stack.wait(r.json()["id"], timeout=90)
    assert train["status"] == "succeeded", train
    assert stack.transitions(train["id"]) == 40 and train["progress"]["steps"] == 40
    bad = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "naf2",
                                    "params": {"gamma": 2}})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "params", "gamma"]
    policy = train["result_policy_id"]
    verify = stack.wait(stack.post("/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": policy,
                                                  "budget": 3}).json()["id"])
    assert verify["status"] in ("succeeded", "not_reached") and 0 <= verify["metrics"]["success_rate"] <= 1
    assert (verify["status"] == "succeeded") == (verify["metrics"]["success_rate"] >= 1.0)
    assert stack.post("/machines/fermi-sim/active-policy", json={"policy": policy}).status_code == 409  # 3 episodes
    assert stack.post("/machines/fermi-sim/active-policy", json={"policy": policy, "force": True}).json()["active"]
    r = stack.post("/machines/fermi-sim/correct", params={"wait": 60},
                   json={"optimizer": "cobyla", "max_steps": 150, "seed": 1})
    assert r.status_code == 200 and r.json()["success"], r.text
    # offline on the real 2020 buffers
    with FERMI.open("rb") as f:
        dataset = stack.post("/datasets", files={"file": (FERMI.name, f)}, data={"name": "fermi-naf2"}).json()
    r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": 60,
                                  "params": small, "dataset": dataset["id"]})
    offline = stack.wait(r.json()["id"], timeout=90)
    assert offline["status"] == "not_verified" and offline["progress"]["steps"] == 60, offline
    assert stack.transitions(offline["id"]) == 0
    import pickle

    from service.store import from_npz

    exported = from_npz(stack.http.get(f"/datasets/{dataset['id']}/export").content)
    with FERMI.open("rb") as f:
        original = pickle.load(f)  # the trusted file shipped with the repository
    for ours, theirs in (("obs", "obs1"), ("actions", "acts"), ("rewards", "rews"), ("next_obs", "obs2")):
        assert (getattr(exported, ours) == original[theirs]).all()


def test_cli_client_commands(stack: Stack, tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from beamtune_cli import app

    runner = CliRunner()
    env = {"BEAMTUNE_URL": stack.url}
    result = runner.invoke(app, ["train", "fermi-sim", "-a", "quadfit", "--budget", "100", "--seed", "0", "--wait",
                                 "--verify-episodes", "0", "--json"], env=env)
    assert result.exit_code == 0, result.output
    run = json.loads(result.output)
    assert run["status"] == "succeeded" and stack.transitions(run["id"]) == 100
    verify = stack.post("/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": run["result_policy_id"],
                                       "budget": 20}).json()  # promotion needs a verified policy (or force)
    assert stack.wait(verify["id"])["status"] == "succeeded"
    result = runner.invoke(app, ["promote", "fermi-sim", str(run["result_policy_id"])], env=env)
    assert result.exit_code == 0 and "now active" in result.output
    result = runner.invoke(app, ["policies", "--json"], env=env)
    assert any(p["active"] and p["id"] == run["result_policy_id"] for p in json.loads(result.output)["items"])
    result = runner.invoke(app, ["runs", "--kind", "train", "--json"], env=env)
    assert json.loads(result.output)["items"][0]["id"] == run["id"]
    result = runner.invoke(app, ["import", str(FERMI), "--name", "cli-import", "--json"], env=env)
    assert result.exit_code == 0, result.output
    dataset = json.loads(result.output)
    out = tmp_path / "export.npz"
    assert runner.invoke(app, ["export", str(out), "--dataset", str(dataset["id"])], env=env).exit_code == 0
    from agents.data import load_fermi_pickle
    from service.store import from_npz

    assert (from_npz(out.read_bytes()).obs == load_fermi_pickle(FERMI).obs).all()
    # bad input: one line, exit 2, no traceback
    result = runner.invoke(app, ["train", "fermi-sim", "-a", "quadfit", "-p", "explore_scale=9"], env=env)
    assert result.exit_code == 2 and "params.explore_scale" in result.output and "Traceback" not in result.output
    from service.client import correct_via_api

    answer = correct_via_api(stack.url, "fermi-sim", optimizer=None, policy=None, max_steps=20, seed=2, progress=True)
    assert answer["success"] and answer["method"] == "policy"
    # `beamtune correct NAME --wait --json` is the control-room button: same keys as the --local form
    result = runner.invoke(app, ["correct", "fermi-sim", "--optimizer", "cobyla", "--max-steps", "200", "--seed", "3",
                                 "--wait", "--json"], env=env)
    assert result.exit_code == 0, result.output
    remote = json.loads(result.output)
    local = json.loads(runner.invoke(app, ["correct", "fermi-sim", "--local", "--seed", "3", "--json"]).output)
    assert {"success", "steps", "initial_intensity", "final_intensity"} <= remote.keys() & local.keys()
    assert remote["success"] and remote["final_intensity"] > 0.95
    result = runner.invoke(app, ["correct", "no-such-machine", "--wait"], env=env)
    assert result.exit_code == 2 and "no-such-machine" in result.output and "Traceback" not in result.output


def test_a_verification_of_a_failing_policy_leaves_the_machine_where_it_found_it(stack: Stack) -> None:
    """Verification episodes start from seeded random settings; a policy that never succeeds would leave
    the machine at the last of them. The run puts it back where it started, within a count, audited."""
    r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "quadfit", "budget": 60,
                                  "params": {"target_offset": 1.0}, "seed": 0, "verify_episodes": 0})
    trained = stack.wait(r.json()["id"], timeout=60)
    assert trained["status"] == "succeeded", trained
    assert stack.post("/machines/fermi-sim/faults", json={"kind": "setting", "seed": 5}).status_code == 200
    start = stack.http.get("/machines/fermi-sim/state").json()["raw_actuators"]
    r = stack.post("/runs", json={"kind": "verify", "machine": "fermi-sim", "policy": trained["result_policy_id"],
                                  "budget": 5})
    done = stack.wait(r.json()["id"], timeout=90)
    assert done["status"] == "not_reached" and done["metrics"]["success_rate"] == 0.0, done
    after = stack.http.get("/machines/fermi-sim/state").json()["raw_actuators"]
    assert max(abs(a - s) for a, s in zip(after, start, strict=True)) <= 1.0, (start, after)
    assert done["metrics"]["safety"]["run"]["left_with"] == "restore_start"
    with make_sessionmaker(make_engine(stack.settings.database_url))() as session:
        writes = session.scalars(select(AuditEvent).where(AuditEvent.run_id == done["id"])
                                 .order_by(AuditEvent.id)).all()
    assert len(writes) > 5 and writes[-1].new_raw is not None  # the episodes moved it; the last write put it back
    assert max(abs(a - s) for a, s in zip(writes[-1].new_raw, start, strict=True)) <= 1.0
