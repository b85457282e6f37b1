"""The command line as a user runs it: a real subprocess, exit codes and JSON."""

import json
import os
import subprocess
import sys
from typing import Any

import pytest

from tests.databases import migrated_sqlite

# Standalone unless a test says otherwise: no service database (a beamtune.db in the checkout would be one).
STANDALONE = {"BEAMTUNE_DATABASE_URL": "sqlite:////nonexistent/beamtune.db"}


def beamtune(*args: str, env: dict | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", "from beamtune_cli import main; main()", *args],
        capture_output=True,
        text=True,
        timeout=120,
        env={**STANDALONE, **(env if env is not None else os.environ)},
    )


@pytest.mark.slow
def test_correct_local_beside_a_service_is_a_run_with_the_lock_and_token(tmp_path):
    """With a service database, `--local` is a run of it: same lock, fencing token and audit as any run."""
    from sqlalchemy import func, select

    from service.db.engine import make_engine, make_sessionmaker
    from service.db.models import AuditEvent, Run
    from service.fencing import current_holder

    url = migrated_sqlite(tmp_path / 'service.db')
    from machine_interface.config import get_machine_config
    from service.machine_state import FaultRequest, inject_fault

    # the service's machine drifted (a fault injection, audited): the correction starts where it is
    inject_fault(make_engine(url), get_machine_config("fermi-sim"), FaultRequest(kind="setting", seed=1), "test")
    refused = beamtune("correct", "fermi-sim", "--local", "--detune", "1",
                       env={**os.environ, "BEAMTUNE_DATABASE_URL": url})
    assert refused.returncode == 2 and "beamtune fault" in refused.stderr  # the shared machine: no private detune
    out = beamtune("correct", "fermi-sim", "--local", "--seed", "1", "--json",
                   env={**os.environ, "BEAMTUNE_DATABASE_URL": url})
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    engine = make_engine(url)
    with make_sessionmaker(engine)() as s:
        run = s.get_one(Run, result["run_id"])
        assert run.kind == "correct" and run.status == "succeeded" and run.created_by.startswith("cli --local")
        audited = s.scalar(select(func.count()).select_from(AuditEvent).where(AuditEvent.run_id == run.id))
    assert result["success"] and audited == result["safety"]["writes"] > 0
    assert current_holder(engine, "fermi-sim") == (1, run.id)
    assert run.metrics["safety"]["run"]["start_setting"] == inject_fault_setting(engine)
    standalone = json.loads(beamtune("correct", "fermi-sim", "--local", "--seed", "1", "--detune", "1",
                                     "--json").stdout)
    assert {k: standalone[k] for k in ("success", "steps", "final_intensity")} == {
        k: result[k] for k in ("success", "steps", "final_intensity")}  # the same correction either way


def inject_fault_setting(engine: Any) -> list[float]:
    """Where the last injected fault put the machine (its audit row)."""
    from sqlalchemy import select

    from service.db.engine import make_sessionmaker
    from service.db.models import AuditEvent

    with make_sessionmaker(engine)() as s:
        row = s.scalars(select(AuditEvent).where(AuditEvent.event == "fault:setting").order_by(AuditEvent.id)).all()
    return list(row[-1].new_raw)


@pytest.mark.slow
def test_correct_local_json():
    out = beamtune("correct", "fermi-sim", "--local", "--optimizer", "cobyla", "--seed", "1", "--detune", "1",
                   "--json")
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["success"] is True and result["confirmed"] is True  # success means a confirmed success
    for key in ("steps", "initial_intensity", "final_intensity", "true_final_intensity", "writes", "readings"):
        assert key in result
    assert result["final_intensity"] > 0.95 and result["readings"] == result["writes"] + 1  # exact readings
    again = json.loads(beamtune("correct", "fermi-sim", "--local", "--optimizer", "cobyla", "--seed", "1",
                                "--detune", "1", "--json").stdout)
    assert again == result  # seeded
    default = json.loads(beamtune("correct", "fermi-sim", "--local", "--seed", "1", "--detune", "1", "--json").stdout)
    assert default["method"] == "peak-model" and default["success"]


def test_correct_local_table():
    out = beamtune("correct", "fermi-sim", "--local", "--optimizer", "nelder-mead", "--seed", "2", "--detune", "2")
    assert out.returncode == 0, out.stderr
    assert "intensity" in out.stdout and "reached the target (confirmed by" in out.stdout


@pytest.mark.parametrize(
    "args, message",
    [
        (["correct", "nope", "--local"], "unknown machine 'nope'"),
        (["--machines", "/nonexistent.toml", "correct", "fermi-sim", "--local"], "machines file not found"),
        (["correct", "fermi-sim", "--local", "--optimizer", "magic"], "unknown optimiser"),
        (["correct", "fermi-sim", "--local", "--hand-over-after", "3"], "only through the service"),
    ],
)
def test_bad_input_gives_one_line_and_exit_code_2(args, message):
    out = beamtune(*args)
    assert out.returncode == 2
    assert message in out.stderr
    assert "Traceback" not in out.stderr


def test_machines_file_from_environment(tmp_path):
    import os

    path = tmp_path / "m.toml"
    path.write_text('[[machines]]\nname = "lab-sim"\nbackend = "fermi_sim"\n')
    out = beamtune("correct", "lab-sim", "--local", "--json", env={**os.environ, "BEAMTUNE_MACHINES": str(path)})
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["success"]


def test_bench_corrections_writes_json(tmp_path):
    path = tmp_path / "c.json"
    out = beamtune("bench", "corrections", "--starts", "5", "--methods", "time-optimal,cobyla", "--json", str(path))
    assert out.returncode == 0, out.stderr
    report = json.loads(path.read_text())
    assert [r["method"] for r in report["results"]] == ["time-optimal", "cobyla"]
    assert report["results"][0]["success_rate"] == 1.0


def test_correct_spells_the_optimisers_as_the_agents_do():
    """`beamtune correct` names the optimisers without importing SciPy; the names must be the agents' own."""
    from agents.optimizers import DEFAULT_METHOD, OPTIMIZERS
    from beamtune_cli.correct import DEFAULT_OPTIMIZER, OPTIMIZER_NAMES

    assert OPTIMIZER_NAMES == OPTIMIZERS and DEFAULT_OPTIMIZER == DEFAULT_METHOD


def test_the_cli_loads_no_heavy_library():
    """`beamtune --help` and the client commands must start quickly: torch, numpy, SciPy, SQLAlchemy and
    matplotlib are imported by the commands that use them, not by the command line itself."""
    code = ("import sys, beamtune_cli, service.client; "
            "print(sorted(m for m in ('torch', 'numpy', 'scipy', 'sqlalchemy', 'matplotlib', 'httpx', "
            "'gymnasium') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"
