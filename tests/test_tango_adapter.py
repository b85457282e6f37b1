"""The TANGO adapter against a real TANGO device server (MultiDeviceTestContext, no database)."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("tango")

from beamtune_cli.correct import ONLY_WRITER_FLAG
from machine_interface.config import TangoConfig, make_env, open_machine
from machine_interface.errors import LimitViolation, MachineError, ReadTimeout
from machine_interface.fermi_sim import REFERENCE
from tests.control_systems import NO_DATABASE, TangoServer, beamtune_cli, toml_file

OFFSET = np.array([-900.0, 700.0, 500.0, -400.0])  # a drifted setting (I ~ 0.3)


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[TangoServer]:
    with TangoServer(tmp_path_factory.mktemp("tango")).running() as srv:
        yield srv


def config(server: TangoServer, **extra: object) -> TangoConfig:
    return TangoConfig.model_validate(server.machine_entry(**extra))


@pytest.mark.slow
def test_correct_cli_on_tango_as_on_the_simulator(server: TangoServer, tmp_path: Path) -> None:
    machine = open_machine(config(server))
    machine.move_to(REFERENCE + OFFSET)
    start_intensity = machine.read_objective().value
    machines = toml_file(tmp_path / "machines.toml", [server.machine_entry()])
    out = beamtune_cli("--machines", str(machines), "correct", "fermi-tango", "--local", "--optimizer", "cobyla",
                       "--json", ONLY_WRITER_FLAG, env=NO_DATABASE)  # the test is the only writer
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout)
    assert result["success"] and result["initial_intensity"] == pytest.approx(start_intensity, abs=0.01)
    assert result["final_intensity"] > 0.95
    final_state = np.asarray(result["trace"][-1]["state"])
    np.testing.assert_allclose(server.setpoints(), REFERENCE - 3000 + 6000 * final_state, atol=1.0)


def test_correct_local_on_a_real_machine_without_a_database_is_refused(server: TangoServer, tmp_path: Path) -> None:
    """No service database, no one-writer lock: `--local` writes a real machine only when told nothing else does."""
    machines = toml_file(tmp_path / "machines.toml", [server.machine_entry()])
    before = server.axis_writes()
    out = beamtune_cli("--machines", str(machines), "correct", "fermi-tango", "--local", env=NO_DATABASE)
    assert out.returncode == 2 and out.stdout == ""
    line = out.stderr.strip()
    assert "\n" not in line and "without the one-writer lock" in line
    assert "BEAMTUNE_DATABASE_URL" in line and ONLY_WRITER_FLAG in line
    assert server.axis_writes() == before  # the machine side: not one axis written


def test_an_outside_move_stops_an_unlocked_correction_where_the_machine_is(
    server: TangoServer, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """With the flag every step's read-back must be the correction's own command within the read-back tolerance: a
    move by another writer of 40 counts (under the tenth of a step allowed beside the lock) stops it, and nothing
    is written after it (no restore over the other writer's setting)."""
    from typer.testing import CliRunner

    from beamtune_cli import app
    from machine_interface.tango_backend import TangoMachine

    open_machine(config(server)).move_to(REFERENCE + OFFSET)
    machines = toml_file(tmp_path / "machines.toml", [server.machine_entry()])
    outsider = server.proxy("tt1")
    ours: list[np.ndarray] = []
    moved_to: list[float] = []
    write = TangoMachine.write_actuators

    def write_then_move(self: TangoMachine, values: np.ndarray) -> None:
        write(self, values)
        ours.append(np.asarray(values, dtype=np.float64).copy())
        if len(ours) == 3:  # another writer, right after the correction's third write, away from its last two
            away = 40.0 if ours[-1][0] >= ours[-2][0] else -40.0
            moved_to.extend([float(ours[-1][0] + away), *ours[-1][1:]])
            outsider.write_attribute("tip", moved_to[0])

    monkeypatch.setattr(TangoMachine, "write_actuators", write_then_move)
    for key, value in NO_DATABASE.items():
        monkeypatch.setenv(key, value)
    result = CliRunner().invoke(app, ["--machines", str(machines), "correct", "fermi-tango", "--local",
                                      "--optimizer", "cobyla", ONLY_WRITER_FLAG])
    assert result.exit_code == 2, result.output
    assert "moved from outside" in result.output and "left the machine where it is" in result.output
    assert len(ours) == 3
    np.testing.assert_allclose(server.setpoints(), moved_to, atol=1e-6)


def test_short_training_run_through_tango(server: TangoServer) -> None:
    from stable_baselines3 import TD3

    env = make_env(config(server))
    model = TD3("MlpPolicy", env, learning_starts=8, train_freq=4, policy_kwargs={"net_arch": [16, 16]}, seed=0)
    model.learn(total_timesteps=24)
    assert env.machine.writes >= 24


def test_limits_hold_under_a_hostile_agent(server: TangoServer) -> None:
    machine = open_machine(config(server, limits=[[130000, 132000]] * 4))
    machine.move_to(REFERENCE)
    rng = np.random.default_rng(0)
    before = np.asarray(server.setpoints())
    for _ in range(15):
        machine.write_actuators(rng.normal(0.0, 1e9, size=4))  # asks for absurd steps and places
        now = np.asarray(server.setpoints())
        assert np.all(now >= 130000) and np.all(now <= 132000)
        assert np.all(np.abs(now - before) <= 500 + 1)
        before = now
    assert machine.clipped_writes == 15
    env = make_env(config(server, limits=[[130000, 132000]] * 4))
    env.reset(options={"from_current": True})
    for _ in range(5):  # an agent asking for steps a million times the allowed one
        before = np.asarray(server.setpoints())
        env.step(np.full(4, 1e6, dtype=np.float32))
        now = np.asarray(server.setpoints())
        assert np.all(now <= 132000) and np.all(np.abs(now - before) <= 500 + 1)
    with pytest.raises(LimitViolation):  # the adapter itself refuses what bypasses the safety layer
        machine.inner.write_actuators(np.full(4, 1e12))
    assert np.all(np.asarray(server.setpoints()) <= 132000)


def test_beam_loss_pauses_and_resumes(server: TangoServer) -> None:
    env = make_env(config(server))
    states: list[tuple[str, str | None]] = []
    env.machine.state_listeners.append(lambda state, reason: states.append((state, reason)))
    env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    server.proxy("charge").DropBeam(0.6)
    t0 = time.monotonic()
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert time.monotonic() - t0 >= 0.6 + 0.2  # waited for the beam, then the settle time
    assert info["paused"] and not info["learnable"] and info["intensity"] > 0.95
    assert states[0][0] == "paused" and "charge" in (states[0][1] or "") and states[-1] == ("running", None)


def test_beam_that_does_not_return_aborts_and_restores(server: TangoServer) -> None:
    machine = open_machine(config(server, beam_wait_timeout_s=0.3))
    machine.move_to(REFERENCE)
    start = machine.current_command()
    with machine.run() as run:
        machine.write_actuators(start + 500)
        server.proxy("charge").SetCharge(0.0)
        try:
            with pytest.raises(MachineError, match="no beam"):
                machine.read_objective()
        finally:
            server.proxy("charge").SetCharge(-1.0)
    assert run.state == "aborted"
    np.testing.assert_allclose(server.setpoints(), start)


def test_cancel_restores_the_start_setting(server: TangoServer) -> None:
    env = make_env(config(server))
    env.machine.move_to(REFERENCE + OFFSET)
    start = np.asarray(server.setpoints())
    with pytest.raises(KeyboardInterrupt), env.machine.run():
        env.reset(options={"from_current": True})
        for _ in range(3):
            env.step(np.full(4, 1 / 12, dtype=np.float32))
        assert not np.allclose(server.setpoints(), start)
        raise KeyboardInterrupt  # the operator pressed abort
    np.testing.assert_allclose(server.setpoints(), start)


def test_stale_readbacks_are_detected_and_counted(server: TangoServer) -> None:
    env = make_env(config(server))
    env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    for mirror in ("tt1", "tt2"):
        server.proxy(mirror).InjectStale(3)
    for _ in range(5):
        env.step(np.full(4, 0.02, dtype=np.float32))
    stats = env.machine.readback
    assert stats.stale == 3 and stats.rereads == 3 and stats.unresolved == 0
    np.testing.assert_allclose(env.machine.read_actuators(), env.machine.current_command(), atol=1.0)
    # Without re-reads a stale read-back is still counted, and reported as unresolved.
    blind = open_machine(config(server, readback_retries=0))
    server.proxy("tt1").InjectStale(1)
    blind.write_actuators(blind.current_command() + 100)
    blind.read_actuators()
    assert blind.report()["readback"]["unresolved"] == 1


def test_server_restart_mid_run_reconnects(server: TangoServer) -> None:
    env = make_env(config(server, reconnect_attempts=6))
    env.machine.move_to(REFERENCE + OFFSET)
    start = np.asarray(server.setpoints())
    with pytest.raises(KeyboardInterrupt), env.machine.run():
        env.reset(options={"from_current": True})
        env.step(np.full(4, 1 / 12, dtype=np.float32))
        server.kill()  # the device server crashes ...
        restart = threading.Timer(0.5, server.start)  # ... and the control room restarts it
        restart.start()
        _, _, _, _, info = env.step(np.full(4, 1 / 12, dtype=np.float32))
        restart.join()
        assert env.machine.inner.reconnects >= 1
        np.testing.assert_allclose(server.setpoints(), info["commanded_raw"], atol=1.0)
        raise KeyboardInterrupt
    np.testing.assert_allclose(server.setpoints(), start)


@pytest.mark.slow
def test_server_gone_fails_cleanly_naming_the_device(server: TangoServer) -> None:
    machine = open_machine(config(server, reconnect_attempts=1))
    machine.move_to(REFERENCE)
    start = server.setpoints()
    try:
        with machine.run() as run:
            machine.write_actuators(REFERENCE + 300)
            server.kill()
            machine.write_actuators(REFERENCE + 600)  # the server is gone: a typed error, no hang
    except ReadTimeout as exc:
        assert "sim/fermi/tt1" in str(exc) and "cannot connect" in str(exc)
    finally:
        server.start()
    # The restore met the dead server too: recorded, not raised over the first error.
    assert run.state == "aborted" and run.restore_error is not None
    assert server.setpoints() == pytest.approx((REFERENCE + 300).tolist())
    machine.abort("retry the restore")  # once the server is back, the restore is retried
    assert run.restore_error is None
    assert server.setpoints() == pytest.approx(start)


def test_unreachable_device_times_out_with_its_name(server: TangoServer) -> None:
    entry = server.machine_entry(reconnect_attempts=0)
    entry["objective"]["device"] = "tango://127.0.0.1:1/sim/fermi/nothing#dbase=no"
    machine = open_machine(TangoConfig.model_validate(entry))
    with pytest.raises(ReadTimeout, match="sim/fermi/nothing"):
        machine.read_objective()


def test_hung_monitor_times_out_with_its_name_and_scalar_objective(server: TangoServer) -> None:
    machine = open_machine(config(server, timeout_s=0.3))
    server.proxy("i0").SetDelay(1.0)
    try:
        with pytest.raises(ReadTimeout, match=r"sim/fermi/i0.* command GetShots: no answer within 0.3 s"):
            machine.read_objective()
    finally:
        server.proxy("i0").SetDelay(0.0)
    entry = server.machine_entry()
    entry["objective"] = {"device": server.device("i0"), "attribute": "intensity"}
    scalar = open_machine(TangoConfig.model_validate(entry))
    scalar.move_to(REFERENCE)
    reading = scalar.read_objective()
    assert reading.value == pytest.approx(1.0, abs=2e-3) and reading.shots == ()  # pedestal noise 3e-4
