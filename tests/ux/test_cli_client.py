"""The CLI as an operator meets it against a real server: keys, summaries, 'did you mean', busy machines,
ready lines, and help on every option."""

from __future__ import annotations

import datetime as dt
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import httpx
import pytest
import typer

from beamtune_cli import app
from machine_interface.config import default_machines
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Episode, MachineLease, Policy, Run
from tests.databases import migrated_sqlite
from tests.ux.conftest import ROOT, serve_api

API = "/api/v1"


def beamtune(*args: str, env: dict[str, str] | None = None, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    """The CLI in its own process, as a user runs it, with no key from the caller's environment."""
    base = {k: v for k, v in os.environ.items() if k not in ("BEAMTUNE_API_KEY", "BEAMTUNE_URL")}
    return subprocess.run([sys.executable, "-m", "beamtune_cli", *args], capture_output=True, text=True,
                          timeout=timeout, env={**base, "PYTHONPATH": str(ROOT), **(env or {})})


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Any:
    """One server for the module (auth on, embedded jobs); a stale training is never reaped here."""
    workdir = tmp_path_factory.mktemp("cli-client")
    with serve_api(workdir, {"viewer": "viewer", "operator": "operator", "admin": "admin"},
                   env={"BEAMTUNE_STALE_AFTER_S": "3600"}) as (base, tokens):
        yield base, tokens, f"sqlite:///{workdir / 'beamtune.db'}"


def test_every_option_and_argument_has_help() -> None:
    """Walk the whole command tree: an option or argument without help text is a question left to the user."""
    missing: list[str] = []

    seen: list[str] = []

    def walk(command: Any, path: str) -> None:  # typer vendors its own click: groups are known by `commands`
        for param in command.params:
            seen.append(f"{path} {param.name}")
            text = getattr(param, "help", None)
            if not text or not str(text).strip():
                missing.append(f"{path} {param.name}")
        for name, sub in getattr(command, "commands", {}).items():
            walk(sub, f"{path} {name}")

    walk(typer.main.get_command(app), "beamtune")
    assert {"beamtune runs kind", "beamtune bench service seconds", "beamtune db upgrade revision"} <= set(seen)
    assert not missing, missing


@pytest.mark.slow
def test_401_names_the_env_var_and_api_key_works(server: Any) -> None:
    base, tokens, _ = server
    out = beamtune("runs", "--url", base)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.count("\n") == 1 and "BEAMTUNE_API_KEY" in out.stderr and "--api-key" in out.stderr
    wrong = beamtune("runs", "--url", base, "--api-key", "bt_wrong")
    assert wrong.returncode == 2 and "refused the key" in wrong.stderr and "BEAMTUNE_API_KEY" in wrong.stderr
    assert beamtune("runs", "--url", base, "--api-key", tokens["viewer"]).returncode == 0
    assert beamtune("runs", "--url", base, env={"BEAMTUNE_API_KEY": tokens["viewer"]}).returncode == 0


def test_run_summary_in_words_and_json_on_request(server: Any) -> None:
    base, tokens, _ = server
    key = ["--url", base, "--api-key", tokens["operator"]]
    done = beamtune("correct", "fermi-sim", "--max-steps", "20", "--seed", "1", "--wait", "--json", "--queue", *key)
    run_id = json.loads(done.stdout)["run_id"]
    text = beamtune("runs", str(run_id), *key)
    assert text.returncode == 0, text.stderr
    lines = text.stdout.splitlines()
    assert lines[0].startswith(f"run {run_id}: correct ") and "fermi-sim" in lines[0]
    raw = json.loads(beamtune("runs", str(run_id), "--json", *key).stdout)
    assert raw["outcome"] and f"  outcome:  {raw['outcome']}" in lines  # the server's words, not the CLI's own
    m = raw["metrics"]
    assert f"  intensity: {m['initial_intensity']:.3f} -> {m['final_intensity']:.3f} ({m['writes']} writes, " \
           f"{m['readings']} readings)" in lines
    assert any(line.strip().startswith("times:") and "took" in line for line in lines)
    assert "{" not in text.stdout  # words, not a JSON dump
    assert raw["id"] == run_id and "metrics" in raw


def test_hand_over_reaches_the_api_which_refuses_it_for_an_optimiser(server: Any) -> None:
    base, tokens, _ = server
    out = beamtune("correct", "fermi-sim", "--optimizer", "cobyla", "--hand-over-after", "3", "--url", base,
                   "--api-key", tokens["operator"])
    assert out.returncode == 2 and "Traceback" not in out.stderr and out.stderr.count("\n") == 1, out.stderr
    assert "hand_over_after applies to a policy's correction; this one uses cobyla" in out.stderr


def test_runs_list_shows_the_servers_outcome_and_tone(server: Any) -> None:
    """The list's outcome column is the server's `outcome` (green/yellow by its tone), not the bare status."""
    base, tokens, _ = server
    key = ["--url", base, "--api-key", tokens["operator"]]
    done = beamtune("correct", "fermi-sim", "--max-steps", "5", "--seed", "3", "--wait", "--json", "--queue", *key)
    run = json.loads(beamtune("runs", str(json.loads(done.stdout)["run_id"]), "--json", *key).stdout)
    listed = beamtune("runs", "--kind", "correct", *key, env={"COLUMNS": "400"})  # no wrapping: one run a line
    assert listed.returncode == 0, listed.stderr
    rows = [[cell.strip() for cell in re.split("[│┃]", line)[1:-1]] for line in listed.stdout.splitlines()
            if re.match("[│┃]", line)]  # rich's header and body rows
    header, row = rows[0], next(r for r in rows if r[0] == str(run["id"]))
    assert run["outcome"] and row[header.index("outcome")] == run["outcome"], (run["outcome"], row)


def _policy(database_url: str, machine: str, confirmed: int) -> int:
    """A trained policy (its training ended a minute ago) with `confirmed` confirmed verification episodes
    since (rows as the jobs leave them: the server's rule counts them, not the CLI)."""
    now = dt.datetime.now(dt.UTC)
    with make_sessionmaker(make_engine(database_url))() as session:
        train = Run(kind="train", machine=machine, algorithm="naf2", budget=10, status="succeeded",
                    started_at=now - dt.timedelta(minutes=2), finished_at=now - dt.timedelta(minutes=1))
        session.add(train)
        session.flush()
        policy = Policy(machine=machine, algorithm="naf2", run_id=train.id, weights=b"-", sha256="0" * 64)
        session.add(policy)
        session.flush()
        if confirmed:
            check = Run(kind="verify", machine=machine, algorithm="naf2", budget=confirmed, status="succeeded",
                        policy_id=policy.id, started_at=now, finished_at=now)
            session.add(check)
            session.flush()
            session.add_all(Episode(run_id=check.id, index=i, length=3, success=True, ended_at=now)
                            for i in range(confirmed))
        session.commit()
        return policy.id


def _promotions(database_url: str, policy: int) -> list[str]:
    with make_sessionmaker(make_engine(database_url))() as session:
        rows = session.query(AuditEvent).filter(AuditEvent.event.startswith("promote")).all()
        return [row.event for row in rows if (row.details or {}).get("policy") == policy]


def test_promote_refuses_an_unverified_policy_in_one_line_unless_forced(server: Any) -> None:
    base, tokens, database_url = server
    key = ["--url", base, "--api-key", tokens["admin"]]
    machine = "fermi-2020-twin"  # not the machine the corrections above use: a fake policy must not run there
    unverified = _policy(database_url, machine, confirmed=5)
    refused = beamtune("promote", machine, str(unverified), *key)
    assert refused.returncode == 2 and "Traceback" not in refused.stderr and refused.stderr.count("\n") == 1
    assert f"policy {unverified} is not verified: 5 confirmed of 5 episodes in verification run" in refused.stderr
    assert "(20 needed in one run)" in refused.stderr and "--force" in refused.stderr, refused.stderr
    assert _promotions(database_url, unverified) == []
    listed = beamtune("policies", "--machine", machine, *key, env={"COLUMNS": "400"})
    # the rule promote applies and the figure of the run it judges by, not the training's closing rate
    assert "no (5/20 confirmed in one run)" in listed.stdout and " 1.00 " in listed.stdout, listed.stdout

    forced = beamtune("promote", machine, str(unverified), "--force", *key)
    assert forced.returncode == 0, forced.stderr
    assert forced.stdout.startswith(f"policy {unverified} is now active on {machine} (not verified: 5 confirmed")
    assert _promotions(database_url, unverified) == ["promote:forced"]

    verified = _policy(database_url, machine, confirmed=20)
    promoted = beamtune("promote", machine, str(verified), *key)  # no --force: no force sent
    assert promoted.returncode == 0 and "(verified: 20 confirmed of 20 episodes" in promoted.stdout, promoted.stderr
    assert _promotions(database_url, verified) == ["promote"]
    operator = beamtune("promote", machine, str(verified), "--force", "--url", base, "--api-key", tokens["operator"])
    assert operator.returncode == 2 and operator.stderr.count("\n") == 1 and "403" in operator.stderr


@pytest.mark.slow
def test_did_you_mean_for_params_and_machines(server: Any) -> None:
    base, tokens, _ = server
    key = ["--url", base, "--api-key", tokens["operator"]]
    out = beamtune("train", "fermi-sim", "-p", "gama=0.9", *key)
    assert out.returncode == 2 and out.stderr.count("\n") == 1
    assert "did you mean 'gamma'?" in out.stderr and "learning_rate" in out.stderr  # the valid names
    out = beamtune("train", "fermi-sm", *key)
    assert out.returncode == 2 and "did you mean 'fermi-sim'?" in out.stderr
    for method, path in (("GET", "/machines/fermi-sm/state"), ("POST", "/machines/fermi-sm/correct")):
        r = httpx.request(method, f"{base}{API}{path}", json={}, headers={"X-API-Key": tokens["operator"]})
        assert r.status_code == 404, r.text
        assert "did you mean 'fermi-sim'?" in r.json()["detail"] and "fermi-2020-twin" in r.json()["detail"]
    r = httpx.get(f"{base}{API}/machines/zzz/state", headers={"X-API-Key": tokens["viewer"]})
    known = ", ".join(sorted(default_machines()))
    assert r.json()["detail"] == f"unknown machine 'zzz'; known: {known}"  # no wild guess
    local = beamtune("correct", "fermi-sm", "--local", env={"BEAMTUNE_DATABASE_URL": "sqlite:////nonexistent/x.db"})
    assert local.returncode == 2 and "did you mean 'fermi-sim'?" in local.stderr


def _hold_machine(database_url: str) -> int:
    """A training that holds fermi-sim (its run row and the machine lease, as a live worker leaves them),
    so that the machine is busy; without the lease the server says, rightly, that it waits for the machine."""
    now = dt.datetime.now(dt.UTC)
    with make_sessionmaker(make_engine(database_url))() as session:
        run = Run(kind="train", machine="fermi-sim", algorithm="naf2", budget=500, status="running",
                  progress={"steps": 120, "budget": 500}, started_at=now, heartbeat_at=now, created_by="test")
        session.add(run)
        session.flush()
        lease = session.get(MachineLease, "fermi-sim") or MachineLease(machine="fermi-sim", token=0)
        lease.token, lease.holder_run_id, lease.holder, lease.claimed_at = lease.token + 1, run.id, "test", now
        session.add(lease)
        session.commit()
        return run.id


def _release(database_url: str, run_id: int) -> None:
    with make_sessionmaker(make_engine(database_url))() as session:
        session.get_one(Run, run_id).status = "cancelled"
        session.commit()


def test_correct_on_a_busy_machine_names_the_run_and_waits_behind_it_on_request(server: Any) -> None:
    base, tokens, database_url = server
    key = ["--url", base, "--api-key", tokens["operator"]]
    holder = _hold_machine(database_url)
    try:
        refused = beamtune("correct", "fermi-sim", *key)
        assert refused.returncode == 3 and "Traceback" not in refused.stderr
        assert refused.stderr.count("\n") == 1 and f"run {holder}" in refused.stderr and "--queue" in refused.stderr
        env = {k: v for k, v in os.environ.items() if k != "BEAMTUNE_API_KEY"} | {"PYTHONPATH": str(ROOT)}
        waiting = subprocess.Popen([sys.executable, "-m", "beamtune_cli", "correct", "fermi-sim", "--queue", "--wait",
                                    "--json", "--max-steps", "10", *key], env=env, stdout=subprocess.PIPE,
                                   stderr=subprocess.PIPE, text=True)
        try:
            assert waiting.stderr is not None
            line = waiting.stderr.readline()  # printed while it waits, not only at the end
            assert f"is queued behind run {holder} (train naf2, running, 120/500 steps)" in line, line
            _release(database_url, holder)
            stdout, _ = waiting.communicate(timeout=120)
        finally:
            waiting.kill()
        assert json.loads(stdout)["status"] in ("succeeded", "not_reached")
    finally:
        _release(database_url, holder)


def test_correct_sends_queue_and_preempt(monkeypatch: pytest.MonkeyPatch) -> None:
    """What reaches the API: queue=false unless --queue (a busy machine must answer 409), preempt=true on request."""
    from typer.testing import CliRunner

    from service.client import Client

    sent: list[dict[str, str]] = []

    def fake(self: Client, method: str, path: str, **kwargs: Any) -> Any:
        sent.append(kwargs.get("params", {}))
        return {"run": {"id": 1, "status": "queued", "metrics": {}, "algorithm": "cobyla"}}

    monkeypatch.setattr(Client, "json", fake)
    runner = CliRunner()
    for flags, expected in (([], {"queue": "false"}), (["--queue"], {"queue": "true"}),
                            (["--preempt"], {"queue": "false", "preempt": "true"})):
        out = runner.invoke(app, ["correct", "fermi-sim", *flags])
        assert out.exit_code == 0, out.output
        assert sent[-1] == expected
    both = runner.invoke(app, ["correct", "fermi-sim", "--queue", "--preempt"])
    assert both.exit_code == 2 and "not both" in both.output


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _first_line(proc: subprocess.Popen[str], needle: str, timeout: float = 60) -> str:
    assert proc.stderr is not None
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        line = proc.stderr.readline()
        if needle in line:
            return line
        if not line and proc.poll() is not None:
            break
    raise AssertionError(f"no line with {needle!r}")


@pytest.mark.slow
def test_serve_worker_and_scheduler_say_when_ready(tmp_path: Path) -> None:
    url = migrated_sqlite(tmp_path / 'ready.db')
    env = {k: v for k, v in os.environ.items() if not k.startswith("BEAMTUNE_")}
    env.update(PYTHONPATH=str(ROOT), BEAMTUNE_DATABASE_URL=url, BEAMTUNE_QUEUE_PREFIX=f"ready-{os.getpid()}")
    port = _free_port()

    def start(*args: str, **extra: str) -> subprocess.Popen[str]:
        return subprocess.Popen([sys.executable, "-m", "beamtune_cli", *args], env=env | extra, text=True,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=tmp_path)

    procs = [start("serve", "--port", str(port)), start("scheduler", "--interval", "60"),
             start("worker", "--burst", BEAMTUNE_REDIS_URL="redis://127.0.0.1:6379/0")]
    try:
        line = _first_line(procs[0], "API ready")
        assert f"http://127.0.0.1:{port}" in line and "ready.db" in line and "embedded" in line
        assert httpx.get(f"http://127.0.0.1:{port}/health").status_code == 200  # ready means ready
        line = _first_line(procs[1], "scheduler ready")
        assert "every 60 s" in line and "ready.db" in line
        line = _first_line(procs[2], "worker")
        assert "ready" in line and f"ready-{os.getpid()}-machine" in line and "redis://127.0.0.1:6379" in line
    finally:
        for proc in procs:
            proc.terminate()
            proc.wait(10)
    two = start("serve", "--port", str(port), "--workers", "2")
    assert two.wait(60) == 2 and "BEAMTUNE_REDIS_URL" in (two.stderr.read() if two.stderr else "")
