"""The safety layer through the service: advisory mode, the audit log, paused runs, cancel restores,
service runs on the real TANGO device server and the real caproto IOC, stale read-backs in the metrics.

One API (embedded mode: the real job code in threads of this process, SQLite, keys with roles) and
one machines file (BEAMTUNE_MACHINES-style, `Settings.machines`) with simulated machines that lose
the beam, the TANGO server and the EPICS IOC. Machine-side writes are counted by the simulated
hardware behind both servers (`axis_writes`), independently of the client and its audit rows.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from typing import Any, ClassVar, Self

import gymnasium as gym
import numpy as np
import pytest
from fastapi.testclient import TestClient
from pydantic import BaseModel, ConfigDict
from sqlalchemy import func, select

from agents import registry
from agents.base import Agent, Callback, Progress
from agents.data import Transitions
from machine_interface.config import AnyMachineConfig, EpicsConfig, TangoConfig, open_machine
from service import auth
from service.api.app import create_app
from service.db.engine import make_engine, make_sessionmaker
from service.db.models import FINISHED_STATUSES, AuditEvent, MachineStateRow, Policy, TransitionRow
from service.settings import Settings
from service.store import activate_policy, save_policy
from tests.control_systems import EPICS_ENV, EpicsIOC, TangoServer, toml_file
from tests.databases import migrated_sqlite
from tests.service import toy_agent

for _key, _value in EPICS_ENV.items():
    os.environ.setdefault(_key, _value)
pytest.importorskip("tango")
pytest.importorskip("caproto")

API = "/api/v1"
FINISHED = tuple(FINISHED_STATUSES)
REF = 131072.0
LIMITS = [[REF - 2000, REF + 2000]] * 4  # narrower than the window (+-3000): clipping must bite
MAX_STEP = 300.0


class HostileConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")


class Hostile(Agent[HostileConfig]):
    """A test agent that asks for absurd moves: huge actions, and raw writes far outside the limits.
    It only ever trains online (that is where it can hurt a machine)."""

    algorithm: ClassVar[str] = "hostile"
    config_class: ClassVar[type[BaseModel]] = HostileConfig

    def _build(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box) -> None:
        """Nothing to build."""

    def add_transitions(self, data: Transitions) -> None:
        """It learns nothing."""

    def learn_offline(self, data: Transitions, budget: int, callback: Callback | None = None) -> Self:
        raise NotImplementedError("the hostile test agent only trains online, on the machine")

    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        env.reset()
        machine = env.unwrapped.machine  # type: ignore[attr-defined]
        for step in range(1, budget + 1):
            sign = 1.0 if step % 2 else -1.0
            env.step(np.full(4, 1e6 * sign, dtype=np.float32))
            machine.write_actuators(np.full(4, 1e12 * sign))  # straight to the safety layer
            if callback is not None and not callback(self, Progress(step, budget, 0, 0.0, {})):
                break
        return self

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[Any, None]:
        return np.full(4, 1e6, dtype=np.float32), None

    def save(self) -> bytes:
        return b"hostile"

    @classmethod
    def load(cls, data: bytes) -> Self:
        return cls()


toy_agent.register()
registry.ALGORITHMS["hostile"] = f"{__name__}:Hostile"


@pytest.fixture(scope="module")
def tango(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TangoServer]:
    with TangoServer(tmp_path_factory.mktemp("tango")).running() as srv:
        srv.proxy("tt1").read_attribute("tip")  # the device creates the simulated hardware (and its state file)
        yield srv


@pytest.fixture(scope="module")
def epics(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EpicsIOC]:
    with EpicsIOC(tmp_path_factory.mktemp("epics")).running() as server:
        yield server


@pytest.fixture(scope="module")
def stack(tango: TangoServer, epics: EpicsIOC, tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    tmp = tmp_path_factory.mktemp("stack")
    machines = toml_file(tmp / "machines.toml", [
        {"name": "sim", "backend": "fermi_sim"},
        # loses the beam for 6 polls (0.15 s apart) after about one write in five
        {"name": "sim-beamloss", "backend": "fermi_sim", "beam_poll_s": 0.15,
         "sim": {"beam_loss_prob": 0.2, "beam_loss_steps": 6, "seed": 3}},
        # loses the beam at once and for good: the run aborts after 0.3 s without beam
        {"name": "sim-nobeam", "backend": "fermi_sim", "beam_poll_s": 0.05, "beam_wait_timeout_s": 0.3,
         "sim": {"beam_loss_prob": 1.0, "beam_loss_steps": 1_000_000}},
        tango.machine_entry("fermi-tango", limits=LIMITS, max_step=MAX_STEP),
        epics.machine_entry("fermi-epics", limits=LIMITS, max_step=MAX_STEP),
    ])
    url = migrated_sqlite(tmp / 'beamtune.db')
    engine = make_engine(url)
    sessions = make_sessionmaker(engine)
    with sessions() as session:
        keys = {role: auth.create_key(session, role, role)[1] for role in auth.ROLES}
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("BEAMTUNE_MACHINES", str(machines))  # as a deployment configures it
        mp.setenv("BEAMTUNE_DATABASE_URL", url)
        mp.delenv("BEAMTUNE_REDIS_URL", raising=False)
        mp.setenv("BEAMTUNE_AUTH_DISABLED", "0")
        app = create_app(Settings())
        with TestClient(app) as client:
            yield {"api": client, "keys": keys, "sessions": sessions}
    engine.dispose()


def load_machines_entry(server: TangoServer | EpicsIOC) -> AnyMachineConfig:
    entry = server.machine_entry()
    return TangoConfig.model_validate(entry) if isinstance(server, TangoServer) else EpicsConfig.model_validate(entry)


def h(stack: dict[str, Any], role: str) -> dict[str, str]:
    return {"X-API-Key": stack["keys"][role]}


def audit_rows(stack: dict[str, Any], **filters: Any) -> list[dict[str, Any]]:
    """Every matching audit row through the API, page by page (pages of 50)."""
    rows: list[dict[str, Any]] = []
    while True:
        page = stack["api"].get(f"{API}/audit", params={**filters, "limit": 50, "offset": len(rows)},
                                headers=h(stack, "viewer")).json()
        rows += page["items"]
        if len(rows) >= page["total"]:
            return rows


def start(stack: dict[str, Any], **body: Any) -> int:
    r = stack["api"].post(f"{API}/runs", json=body, headers=h(stack, "operator"))
    assert r.status_code == 202, r.text
    return int(r.json()["id"])


def wait(stack: dict[str, Any], run_id: int, timeout: float = 60.0) -> tuple[dict[str, Any], list[dict[str, Any]]]:
    """Poll GET /runs/{id} until the run ends; returns the final run and every polled state."""
    seen: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        run = stack["api"].get(f"{API}/runs/{run_id}", headers=h(stack, "viewer")).json()
        seen.append(run)
        if run["status"] in FINISHED:
            return run, seen
        time.sleep(0.05)
    raise AssertionError(f"run {run_id} did not end within {timeout} s: {seen[-1]}")


def activate(stack: dict[str, Any], machine: str) -> None:
    with stack["sessions"]() as session:
        policy = save_policy(session, machine=machine, algorithm="quadfit", weights=toy_agent.QuadFit().save(),
                             run_id=None, kind="final", steps=0)
        activate_policy(session, policy)
        session.commit()


def audit_total(stack: dict[str, Any]) -> int:
    with stack["sessions"]() as session:
        return int(session.scalar(select(func.count()).select_from(AuditEvent)) or 0)


# -- advisory mode -----------------------------------------------------------------------------
def sim_row(stack: dict[str, Any]) -> tuple[Any, ...]:
    with stack["sessions"]() as session:
        row = session.get(MachineStateRow, "sim")
        return (None,) if row is None else (row.version, row.state, row.updated_at)


def test_advise_writes_nothing_on_the_simulator_and_on_tango(stack: dict[str, Any], tango: TangoServer) -> None:
    api = stack["api"]
    assert api.post(f"{API}/machines/sim/advise", headers=h(stack, "viewer")).json()["policy"] is None
    assert api.post(f"{API}/machines/nowhere/advise", headers=h(stack, "viewer")).status_code == 404
    assert api.post(f"{API}/machines/sim/advise").status_code == 401
    for machine in ("sim", "fermi-tango"):
        activate(stack, machine)
    tango.proxy("tt1").write_attribute("tip", REF + 900)  # off the centre, so the policy proposes a move
    before_audit, before_writes, before_setting = audit_total(stack), tango.axis_writes(), tango.setpoints()
    before_sim = sim_row(stack)
    sim = api.post(f"{API}/machines/sim/advise", headers=h(stack, "viewer")).json()
    advice = api.post(f"{API}/machines/fermi-tango/advise", headers=h(stack, "viewer")).json()
    assert audit_total(stack) == before_audit  # nothing written: no audit row ...
    assert sim_row(stack) == before_sim  # ... no write of the simulator's shared state (nor of its noise stream)
    assert tango.axis_writes() == before_writes and tango.setpoints() == before_setting  # ... and no write
    for a in (sim, advice):
        assert a["policy"] is not None and "nothing was sent" in a["message"]
        assert len(a["state"]) == 4 and len(a["proposed_state"]) == 4 and a["intensity"] is not None
    current, proposed = np.array(advice["current_raw"]), np.array(advice["proposed_raw"])
    np.testing.assert_allclose(current, before_setting, atol=1.0)
    # the policy steers to the centre: the proposal moves, within one safety-layer step
    assert np.abs(proposed - current).max() > 0 and np.abs(proposed - current).max() <= MAX_STEP + 1e-9
    np.testing.assert_allclose(np.array(advice["proposed_state"]), (proposed - REF + 3000) / 6000)
    # the env's own action mapping: this machine's max step is 300 counts = 0.05 of the window, not 1/12
    assert max(abs(v) for v in advice["action"]) == pytest.approx(MAX_STEP / 6000)


# -- services on real adapters; the audit log; limits under a hostile agent --------------------
@pytest.mark.parametrize("machine", ["fermi-tango", "fermi-epics"])
def test_correction_and_training_on_real_servers_audit_every_write(
    stack: dict[str, Any], tango: TangoServer, epics: EpicsIOC, machine: str
) -> None:
    server = tango if machine == "fermi-tango" else epics
    api = stack["api"]
    drifted = open_machine(load_machines_entry(server))  # test set-up, outside the service: a drifted machine
    drifted.move_to(REF + np.array([-900.0, 700.0, 500.0, -400.0]))
    drifted.close()
    writes0, audit0 = server.axis_writes(), len(audit_rows(stack, machine=machine))
    r = api.post(f"{API}/machines/{machine}/correct", params={"wait": 60},
                 json={"optimizer": "cobyla", "max_steps": 25, "seed": 1}, headers=h(stack, "operator"))
    assert r.status_code == 200, r.text
    correction = r.json()
    assert correction["run"]["status"] == "succeeded", correction["run"]["error"]
    assert correction["run"]["created_by"] == "operator"
    train_id = start(stack, kind="train", machine=machine, algorithm="quadfit", budget=12, seed=0, verify_episodes=0)
    train, _ = wait(stack, train_id)
    assert train["status"] == "succeeded", train["error"]
    rows = audit_rows(stack, machine=machine)[audit0:]
    assert (server.axis_writes() - writes0) == 4 * len(rows) > 0  # every machine write has its audit row
    by_run = {run_id: [r for r in rows if r["run_id"] == run_id] for run_id in (correction["run"]["id"], train_id)}
    assert sum(len(v) for v in by_run.values()) == len(rows)
    for run_id, run_rows in by_run.items():
        assert run_rows and all(r["api_key_name"] == "operator" for r in run_rows)
        assert audit_rows(stack, run=run_id) == run_rows
        assert [r["old_raw"] for r in run_rows[1:]] == [r["new_raw"] for r in run_rows[:-1]]  # a chain of writes
    np.testing.assert_allclose(rows[-1]["new_raw"], server.setpoints(), atol=0.5)
    assert correction["run"]["metrics"]["safety"]["writes"] == len(by_run[correction["run"]["id"]])
    # filters and pagination
    assert audit_rows(stack, key="operator", machine=machine)[audit0:] == rows
    assert audit_rows(stack, key="admin", machine=machine) == []
    page = api.get(f"{API}/audit", params={"run": train_id, "limit": 2, "offset": 1},
                   headers=h(stack, "viewer")).json()
    assert page["total"] == len(by_run[train_id]) and page["items"] == by_run[train_id][1:3]
    first, last = rows[0]["time"], rows[-1]["time"]
    window = audit_rows(stack, machine=machine, since=first, until=last)
    assert window[0] == rows[0] and rows[-1] not in window  # since inclusive, until exclusive
    bad = api.get(f"{API}/audit", params={"since": last, "until": first}, headers=h(stack, "viewer"))
    assert bad.status_code == 422 and "before" in bad.text
    assert api.get(f"{API}/audit", params={"since": "yesterday"}, headers=h(stack, "viewer")).status_code == 422


def test_limits_hold_under_a_hostile_agent_through_the_api(stack: dict[str, Any], tango: TangoServer) -> None:
    run_id = start(stack, kind="train", machine="fermi-tango", algorithm="hostile", budget=8, verify_episodes=0)
    run, _ = wait(stack, run_id)
    assert run["status"] == "succeeded", run["error"]
    rows = audit_rows(stack, run=run_id)
    assert len(rows) >= 16 and run["metrics"]["safety"]["clipped_writes"] >= 8  # every direct write at least
    for row in rows:
        new, old = np.array(row["new_raw"]), np.array(row["old_raw"])
        assert np.all(new >= REF - 2000) and np.all(new <= REF + 2000)
        assert np.abs(new - old).max() <= MAX_STEP + 1e-6
    setting = np.array(tango.setpoints())
    assert np.all(setting >= REF - 2000) and np.all(setting <= REF + 2000)


# -- paused runs, aborts, learnable steps ------------------------------------------------------
@pytest.mark.slow
def test_beam_loss_pauses_the_run_visibly_and_paused_steps_are_not_learned(stack: dict[str, Any]) -> None:
    run_id = start(stack, kind="train", machine="sim-beamloss", algorithm="quadfit", budget=30, seed=0,
                   verify_episodes=0)
    run, seen = wait(stack, run_id)
    assert run["status"] == "succeeded", run["error"]
    paused = [s for s in seen if s["status"] == "paused"]
    assert paused and "beam" in paused[0]["progress"]["paused_reason"]
    assert run["metrics"]["safety"]["pauses"] >= 1
    with stack["sessions"]() as session:
        flags = session.scalars(
            select(TransitionRow.learnable).where(TransitionRow.run_id == run_id).order_by(TransitionRow.id)
        ).all()
        weights = session.get_one(Policy, run["result_policy_id"]).weights
    assert len(flags) == 30 and 0 < flags.count(False) < 30
    # back to running after the pause: learnable steps follow the paused ones (a poller can miss the
    # short "running" phase on a fast machine, the stored steps cannot)
    first_paused = flags.index(False)
    assert True in flags[first_paused:]
    agent = toy_agent.QuadFit.load(weights)
    assert len(agent.states) == flags.count(True)  # the agent learned from the learnable steps only


def test_beam_that_never_returns_fails_the_run_and_restores(stack: dict[str, Any]) -> None:
    run_id = start(stack, kind="train", machine="sim-nobeam", algorithm="quadfit", budget=20, seed=0)
    run, seen = wait(stack, run_id)
    assert run["status"] == "failed" and "RunAborted" in run["error"] and "no beam for 0.3 s" in run["error"]
    assert any(s["status"] == "paused" for s in seen)
    rows = audit_rows(stack, run=run_id)
    assert len(rows) >= 2  # the ramp to the random start, then the ramp back
    np.testing.assert_allclose(rows[-1]["new_raw"], rows[0]["old_raw"])  # restored to the start setting


# -- cancel restores the start setting --------------------------------------------------------
@pytest.mark.parametrize("machine", ["sim", "fermi-tango"])
def test_cancel_restores_the_start_setting(stack: dict[str, Any], tango: TangoServer, machine: str) -> None:
    before, writes_before = tango.setpoints(), tango.axis_writes()
    run_id = start(stack, kind="train", machine=machine, algorithm="quadfit", budget=400, seed=0,
                   params={"step_delay_s": 0.05})
    deadline = time.monotonic() + 30
    while stack["api"].get(f"{API}/runs/{run_id}", headers=h(stack, "viewer")).json()["progress"].get("steps", 0) < 5:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert stack["api"].post(f"{API}/runs/{run_id}/cancel", headers=h(stack, "operator")).status_code == 202
    run, _ = wait(stack, run_id)
    assert run["status"] == "cancelled"
    rows = audit_rows(stack, run=run_id)
    assert len(rows) > 5 and not np.allclose(rows[-2]["new_raw"], rows[0]["old_raw"])
    np.testing.assert_allclose(rows[-1]["new_raw"], rows[0]["old_raw"])  # the restore is in the audit log
    if machine == "fermi-tango":
        np.testing.assert_allclose(tango.setpoints(), before, atol=0.5)
        assert tango.axis_writes() - writes_before == 4 * len(rows)  # the restoring ramp included


# -- stale read-backs are counted in the run's metrics ------------------------------------------
@pytest.mark.slow
def test_stale_readbacks_reported_in_the_metrics(stack: dict[str, Any], tango: TangoServer) -> None:
    tango.proxy("tt1").write_attribute("tip", REF + 900)  # off the optimum: the correction has to move
    tango.proxy("tt1").InjectStale(3)
    r = stack["api"].post(f"{API}/machines/fermi-tango/correct", params={"wait": 60},
                          json={"optimizer": "cobyla", "max_steps": 10, "seed": 0}, headers=h(stack, "operator"))
    run = r.json()["run"]
    readback = run["metrics"]["safety"]["readback"]
    # three stale writes injected; a ramp's intermediate writes are not read back, so up to three are seen
    assert 1 <= readback["stale"] <= 3 and readback["checks"] > readback["stale"]
    assert readback["rereads"] >= readback["stale"] and readback["unresolved"] == 0
    assert run["progress"]["readback_stale"] == readback["stale"]
