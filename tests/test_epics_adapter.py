"""The EPICS adapter against a real caproto IOC (a subprocess bound to loopback)."""

from __future__ import annotations

import json
import os
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from beamtune_cli.correct import ONLY_WRITER_FLAG
from tests.control_systems import EPICS_ENV, NO_DATABASE, EpicsIOC, beamtune_cli, toml_file

# caproto reads its search back-off when first imported: set it before any test imports caproto.
for _key, _value in EPICS_ENV.items():
    os.environ.setdefault(_key, _value)

pytest.importorskip("caproto")

from machine_interface.config import EpicsConfig, make_env, open_machine  # noqa: E402
from machine_interface.errors import LimitViolation, ReadTimeout  # noqa: E402
from machine_interface.fermi_sim import REFERENCE  # noqa: E402

OFFSET = np.array([-900.0, 700.0, 500.0, -400.0])


@pytest.fixture(scope="module")
def ioc(tmp_path_factory: pytest.TempPathFactory) -> Iterator[EpicsIOC]:
    with EpicsIOC(tmp_path_factory.mktemp("epics")).running() as server:
        yield server


def config(ioc: EpicsIOC, **extra: object) -> EpicsConfig:
    return EpicsConfig.model_validate(ioc.machine_entry(**extra))


@pytest.mark.slow
def test_correct_cli_on_epics_as_on_the_simulator(ioc: EpicsIOC, tmp_path: Path) -> None:
    machine = open_machine(config(ioc))
    machine.move_to(REFERENCE + OFFSET)
    start_intensity = machine.read_objective().value
    machine.inner.close()
    machines = toml_file(tmp_path / "machines.toml", [ioc.machine_entry()])
    out = beamtune_cli("--machines", str(machines), "correct", "fermi-epics", "--local", "--optimizer", "cobyla",
                       "--json", ONLY_WRITER_FLAG, env=NO_DATABASE)  # the test is the only writer
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["success"] and result["initial_intensity"] == pytest.approx(start_intensity, abs=0.01)
    final_state = np.asarray(result["trace"][-1]["state"])
    np.testing.assert_allclose(ioc.setpoints(), REFERENCE - 3000 + 6000 * final_state, atol=1.0)


def test_limits_hold_under_a_hostile_agent(ioc: EpicsIOC) -> None:
    machine = open_machine(config(ioc, limits=[[130000, 132000]] * 4))
    machine.move_to(REFERENCE)
    rng = np.random.default_rng(1)
    before = np.asarray(ioc.setpoints())
    for _ in range(10):
        machine.write_actuators(rng.normal(0.0, 1e9, size=4))
        now = np.asarray(ioc.setpoints())
        assert np.all(now >= 130000) and np.all(now <= 132000)
        assert np.all(np.abs(now - before) <= 500 + 1)
        before = now
    with pytest.raises(LimitViolation):
        machine.inner.write_actuators(np.full(4, -5.0e9))
    machine.close()


def test_beam_loss_pauses_resumes_and_stale_readbacks_are_counted(ioc: EpicsIOC) -> None:
    env = make_env(config(ioc))
    states: list[tuple[str, str | None]] = []
    env.machine.state_listeners.append(lambda state, reason: states.append((state, reason)))
    env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    control = open_machine(config(ioc)).inner
    control._write("FERMI:CHARGE:DROP", 0.5)  # the beam is off for half a second
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["paused"] and not info["learnable"] and info["intensity"] > 0.95
    assert states[0][0] == "paused" and "FERMI:CHARGE" in (states[0][1] or "") and states[-1] == ("running", None)

    control._write("FERMI:STALE", 2)  # the next two writes of every axis leave a stale read-back
    for _ in range(4):
        env.step(np.full(4, 0.02, dtype=np.float32))
    stats = env.machine.readback
    assert stats.stale == 2 and stats.rereads == 2 and stats.unresolved == 0
    env.machine.close()
    control.close()


@pytest.mark.slow
def test_cancel_restores_and_an_ioc_restart_reconnects(ioc: EpicsIOC) -> None:
    env = make_env(config(ioc, reconnect_attempts=8))
    env.machine.move_to(REFERENCE + OFFSET)
    start = np.asarray(ioc.setpoints())
    with pytest.raises(KeyboardInterrupt), env.machine.run():
        env.reset(options={"from_current": True})
        env.step(np.full(4, 1 / 12, dtype=np.float32))
        ioc.kill()  # the IOC crashes and is restarted
        restart = threading.Timer(0.3, ioc.start)
        restart.start()
        _, _, _, _, info = env.step(np.full(4, 1 / 12, dtype=np.float32))
        restart.join()
        # The step was sent while the IOC was down and landed on the restarted one: caproto either
        # waited for the circuit within its timeout or the adapter retried (`reconnects`); which
        # of the two depends on timing, the outcome must not.
        np.testing.assert_allclose(ioc.setpoints(), info["commanded_raw"], atol=1.0)
        raise KeyboardInterrupt  # the operator cancels: back to where the run started
    np.testing.assert_allclose(ioc.setpoints(), start)
    env.machine.close()


def test_missing_pv_times_out_with_its_name(ioc: EpicsIOC) -> None:
    entry = ioc.machine_entry(reconnect_attempts=0, timeout_s=0.5)
    entry["objective"]["pv"] = "FERMI:NO:SUCH:PV"
    machine = open_machine(EpicsConfig.model_validate(entry))
    with pytest.raises(ReadTimeout, match="FERMI:NO:SUCH:PV"):
        machine.read_objective()
    machine.close()


def test_hung_monitor_times_out_and_scalar_pv_without_readback(ioc: EpicsIOC) -> None:
    machine = open_machine(config(ioc, timeout_s=0.3, reconnect_attempts=0))
    control = open_machine(config(ioc)).inner
    control._write("FERMI:I0:DELAY", 1.0)
    try:
        with pytest.raises(ReadTimeout, match="FERMI:I0:SHOTS read"):
            machine.read_objective()
    finally:
        control._write("FERMI:I0:DELAY", 0.0)
    entry = ioc.machine_entry()
    entry["objective"] = {"pv": "FERMI:I0"}
    entry["actuators"] = [{"setpoint": a["setpoint"]} for a in entry["actuators"]]  # set-points read back
    scalar = open_machine(EpicsConfig.model_validate(entry))
    scalar.move_to(REFERENCE)
    np.testing.assert_allclose(scalar.read_actuators(), REFERENCE)
    reading = scalar.read_objective()
    assert reading.value == pytest.approx(1.0, abs=2e-3) and reading.shots == ()  # pedestal noise 3e-4
    for m in (machine, scalar):
        m.close()
    control.close()
