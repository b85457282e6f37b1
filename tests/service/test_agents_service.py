"""The real agents through the deployed service (uvicorn API, `rq` workers, PostgreSQL, Redis), and one
state per simulated machine across two API processes and two workers.

For naf2, ae-dyna-sac and me-trpo, with small budgets and `track_commands` on a simulator whose
read-backs are stale a third of the time: offline training from an imported dataset, a training
killed with SIGKILL and resumed, and a scheduled re-training from the machine's stored data. After
each, the policy's own data (NAF's replay buffer, AE-DYNA's model data) is compared with the store:
it must hold the stored transitions with their *commanded* settings, not the stale read-backs.
"""

from __future__ import annotations

import datetime as dt
import os
import signal
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from agents.registry import load_agent
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import AuditEvent, Policy
from service.runs.dispatch import RQDispatcher
from service.scheduler import Scheduler
from service.store import load_transitions, to_npz
from tests.control_systems import toml_file
from tests.service.conftest import _truncate
from tests.service.test_workers import Stack
from tests.test_agent_contract import held_states, random_walk

pytestmark = pytest.mark.slow  # servers, workers or a whole shift: `make check` leaves it out

MACHINE = "sim-lag"  # stale read-backs (lag 0.3) and a settle time, so a kill lands mid-run
# The MLP ensemble for the model-based agents: this test is about the store and the commanded settings, and
# the default model's ridge fits would take most of its time (its own tests: tests/test_physics_residual.py).
SMALL: dict[str, dict[str, Any]] = {
    "naf2": {"hidden_sizes": [32, 32], "gradient_steps": 2, "batch_size": 32, "warmup_steps": 20},
    "ae-dyna-sac": {"net_arch": [32, 32], "initial_steps": 30, "batch_steps": 20, "epoch_steps": 300, "max_epochs": 1,
                    "learning_starts": 100, "ensemble": {"model": "ensemble", "max_epochs": 30}},
    "me-trpo": {"net_arch": [32, 32], "n_envs": 4, "n_steps": 64, "initial_steps": 30, "batch_steps": 20,
                "epoch_steps": 256, "max_epochs": 1, "ensemble": {"model": "ensemble", "max_epochs": 30}},
}
OFFLINE_BUDGET = {"naf2": 200, "ae-dyna-sac": 600, "me-trpo": 512}  # updates
BUDGET, CHECKPOINT_EVERY = 90, 30


@pytest.fixture(scope="module")
def stack(pg_url: str, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Stack]:
    engine = make_engine(pg_url)
    _truncate(engine)
    engine.dispose()
    tmp = tmp_path_factory.mktemp("agents")
    machines = toml_file(tmp / "machines.toml", [
        {"name": "fermi-sim", "backend": "fermi_sim"},
        {"name": MACHINE, "backend": "fermi_sim", "settle_s": 0.02, "sim": {"lag": 0.3, "seed": 1}},
    ])
    s = Stack(pg_url, tmp, env={"BEAMTUNE_MACHINES": str(machines)})
    yield s
    s.close()


def _agent(stack: Stack, policy_id: int, algorithm: str) -> Any:
    weights = stack.http.get(f"/policies/{policy_id}/weights")
    assert weights.status_code == 200
    return load_agent(algorithm, weights.content)


def _writes(stack: Stack, run_id: int) -> list[AuditEvent]:
    with make_sessionmaker(make_engine(stack.settings.database_url))() as s:
        return list(s.scalars(select(AuditEvent).where(AuditEvent.run_id == run_id).order_by(AuditEvent.id)).all())


def _kill_after_checkpoint(stack: Stack, run_id: int, tail: int = 10) -> tuple[int, int]:
    """SIGKILL the worker driving `run_id` once a checkpoint is stored and `tail` more steps are recorded;
    returns (checkpoint steps, recorded steps) as the store has them after the kill."""
    running = stack.wait(run_id, until=("running",), timeout=60)
    sessions = make_sessionmaker(make_engine(stack.settings.database_url))
    deadline = time.monotonic() + 90
    while time.monotonic() < deadline:
        with sessions() as s:
            steps = s.scalar(select(func.max(Policy.steps)).where(Policy.run_id == run_id))
        if steps is not None and stack.transitions(run_id) >= steps + tail:
            break
        time.sleep(0.05)
    else:
        raise AssertionError(f"run {run_id} stored no checkpoint: {stack.run(run_id)}")
    pid = int(running["worker"].split(":")[1])
    victim = next(p for p in stack.procs if p.pid == pid)
    os.kill(pid, signal.SIGKILL)
    victim.wait(10)
    stack.start_worker()
    failed = stack.wait(run_id, timeout=30)
    assert failed["status"] == "failed" and "heartbeat" in failed["error"], failed
    with sessions() as s:
        checkpoint = s.scalar(select(func.max(Policy.steps)).where(Policy.run_id == run_id))
    return int(checkpoint or 0), stack.transitions(run_id)


@pytest.mark.parametrize("algorithm", ["naf2", "ae-dyna-sac", "me-trpo"])
def test_real_agents_train_offline_resume_after_kill_and_retrain_from_the_store(stack: Stack, algorithm: str) -> None:
    engine = make_engine(stack.settings.database_url)
    params = {**SMALL[algorithm], "track_commands": True}

    # 1. offline, from an imported dataset that carries its commanded settings
    data = random_walk(150, seed=len(algorithm), lag=0.3)
    assert data.command is not None and not np.allclose(data.command, data.obs)
    upload = stack.post("/datasets", files={"file": (f"walk-{algorithm}.npz", to_npz(data))},
                        data={"name": f"walk-{algorithm}", "machine": MACHINE})
    assert upload.status_code == 201, upload.text
    r = stack.post("/runs", json={"kind": "train", "machine": MACHINE, "algorithm": algorithm, "params": params,
                                  "budget": OFFLINE_BUDGET[algorithm], "dataset": upload.json()["id"], "seed": 0})
    assert r.status_code == 202, r.text
    offline = stack.wait(r.json()["id"], timeout=120)
    assert offline["status"] == "not_verified" and offline["progress"]["steps"] == OFFLINE_BUDGET[algorithm], offline
    assert stack.transitions(offline["id"]) == 0 and _writes(stack, offline["id"]) == []  # the machine untouched
    agent = _agent(stack, offline["result_policy_id"], algorithm)
    np.testing.assert_allclose(held_states(agent)[: len(data)], data.command, atol=1e-6)
    assert agent.updates >= OFFLINE_BUDGET[algorithm] and offline["metrics"]["compute"]["compute_seconds"] > 0

    # 2. online on the machine, SIGKILL of its worker after a checkpoint, then resume
    r = stack.post("/runs", json={"kind": "train", "machine": MACHINE, "algorithm": algorithm, "params": params,
                                  "budget": BUDGET, "seed": 0, "checkpoint_every": CHECKPOINT_EVERY,
                                  "verify_episodes": 0})
    run_id = r.json()["id"]
    checkpoint, kept = _kill_after_checkpoint(stack, run_id)
    assert stack.post(f"/runs/{run_id}/resume").status_code == 202
    resumed = stack.wait(run_id, timeout=180)
    assert resumed["status"] == "succeeded" and resumed["attempts"] == 2, resumed
    assert resumed["progress"]["steps"] == BUDGET and stack.transitions(run_id) == BUDGET
    assert resumed["progress"]["resumed_tail"] == kept - checkpoint > 0  # the stored tail went back in
    stored = load_transitions(engine, run_ids=[run_id], learnable_only=True)
    assert stored.command is not None and len(stored) == BUDGET and not np.allclose(stored.command, stored.obs)
    agent = _agent(stack, resumed["result_policy_id"], algorithm)
    held = held_states(agent)
    assert len(held) == BUDGET  # the checkpoint's rows, the tail and the rest: nothing lost, nothing twice
    np.testing.assert_allclose(held, stored.command, atol=1e-6)

    # 3. a schedule's re-training starts from the machine's store (with its commands), then adds fresh steps
    sessions = make_sessionmaker(engine)
    before = load_transitions(engine, machine=MACHINE, source="real", learnable_only=True)
    schedule = stack.post("/schedules", json={"name": f"nightly-{algorithm}", "machine": MACHINE, "cron": "0 2 * * *",
                                              "algorithm": algorithm, "budget": 20, "params": params,
                                              "verify_episodes": 2}).json()
    settings = stack.settings.model_copy(update={"machines": stack.env["BEAMTUNE_MACHINES"]})  # the stack's file
    scheduler = Scheduler(sessions, RQDispatcher(settings), settings)
    due = dt.datetime.fromisoformat(schedule["next_due_at"])
    fired = scheduler.tick(due)["fired"]
    assert len(fired) == 1
    retrain = stack.wait(fired[0], timeout=120)
    assert retrain["status"] == "succeeded" and retrain["progress"]["stored_transitions"] == len(before), retrain
    agent = _agent(stack, retrain["result_policy_id"], algorithm)
    held = held_states(agent)
    assert before.command is not None and len(held) == len(before) + 20
    np.testing.assert_allclose(held[: len(before)], before.command, atol=1e-6)
    deadline = time.monotonic() + 120
    while not (decided := scheduler.tick(due)["decided"]) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert decided == [retrain["id"]] and "promotion" in stack.run(retrain["id"])["metrics"]
    assert stack.http.delete(f"/schedules/{schedule['id']}").status_code == 204  # it must not fire for the next one


def test_a_correction_starts_and_ends_where_the_state_says_across_apis_and_workers(stack: Stack) -> None:
    """One simulated machine: a fault injected through one API process, read through the other, a training
    on one worker and a correction waiting on the other; every start and end is the state before and after,
    and the audit log's first and last write."""
    other = stack.start_api()
    fault = other.post("/machines/fermi-sim/faults", json={"kind": "setting", "seed": 11})
    assert fault.status_code == 200, fault.text
    before = stack.http.get("/machines/fermi-sim/state").json()
    assert before["raw_actuators"] == fault.json()["new_raw"] and before["intensity"] < 0.95
    train = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": "naf2", "budget": 40,
                                      "params": SMALL["naf2"], "seed": 0, "verify_episodes": 0}).json()["id"]
    stack.wait(train, until=("running",))
    correction = other.post("/machines/fermi-sim/correct", params={"queue": "true"},
                            json={"optimizer": "cobyla", "max_steps": 80, "seed": 1})
    assert correction.status_code == 202, correction.text  # queued behind the training, in the machine's line
    trained, corrected = stack.wait(train, timeout=90), stack.wait(correction.json()["run"]["id"], timeout=90)
    assert trained["status"] == "succeeded" and corrected["status"] in ("succeeded", "not_reached"), corrected
    # no worker held the correction while the training ran: it started once the training had ended
    assert dt.datetime.fromisoformat(corrected["started_at"]) >= dt.datetime.fromisoformat(trained["finished_at"])
    after = stack.http.get("/machines/fermi-sim/state").json()
    assert other.get("/machines/fermi-sim/state").json()["raw_actuators"] == after["raw_actuators"]
    train_writes, correct_writes = _writes(stack, train), _writes(stack, corrected["id"])
    # the training started where the fault left the machine, the correction where the training left it
    # (audit rows hold the set-points sent; the simulated piezos take whole counts: within half a count)
    assert trained["metrics"]["safety"]["run"]["start_setting"] == before["raw_actuators"] == train_writes[0].old_raw
    start = corrected["metrics"]["safety"]["run"]["start_setting"]
    np.testing.assert_allclose(start, train_writes[-1].new_raw, atol=0.5)
    assert start == correct_writes[0].old_raw
    np.testing.assert_allclose(after["raw_actuators"], correct_writes[-1].new_raw, atol=0.5)
    assert corrected["metrics"]["final_setting"] == correct_writes[-1].new_raw
    assert corrected["metrics"]["trace"][0]["state"] == pytest.approx(
        [(v - 128072.0) / 6000.0 for v in start])  # the first reading is at the start: nothing moved before it


@pytest.mark.parametrize("algorithm", ["ae-dyna-sac", "me-trpo"])
def test_a_cancel_in_the_model_phase_stops_the_training_there(stack: Stack, algorithm: str) -> None:
    """A model fit of many epochs between two real steps: the run shows the phase while it fits, and a cancel
    stops it inside the fit (or the controller's training after it), with no real step after the cancel."""
    long_fit = {"model": "ensemble", "max_epochs": 100_000, "patience": 10_000}
    params = {**SMALL[algorithm], "ensemble": long_fit}
    r = stack.post("/runs", json={"kind": "train", "machine": "fermi-sim", "algorithm": algorithm, "params": params,
                                  "budget": 200, "seed": 0, "verify_episodes": 0})
    assert r.status_code == 202, r.text
    run_id = r.json()["id"]
    deadline = time.monotonic() + 120
    while (run := stack.run(run_id))["progress"].get("phase") not in ("model_fit", "controller"):
        assert run["status"] in ("queued", "running") and time.monotonic() < deadline, run
        time.sleep(0.1)
    steps_at_cancel = stack.transitions(run_id)
    assert stack.post(f"/runs/{run_id}/cancel").status_code == 202
    done = stack.wait(run_id, timeout=120)
    assert done["status"] == "cancelled", done
    assert "stopped during its" in done["progress"]["stopped_in"], done["progress"]
    assert stack.transitions(run_id) == steps_at_cancel == SMALL[algorithm]["initial_steps"]
