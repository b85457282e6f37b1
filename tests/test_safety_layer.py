"""The safety layer on the simulated FERMI: runs, aborts, pauses, floor, read-back checks, dial-in."""

from __future__ import annotations

import numpy as np
import pytest

from machine_interface.config import FermiSimConfig, make_env, open_machine
from machine_interface.fermi_sim import REFERENCE, FermiSim
from machine_interface.safety import RunAborted, SafeMachine, SafetyPolicy, run_window
from machine_interface.success import SuccessConfig

EXACT = SuccessConfig(noise=0.0)  # the noise-free simulator's readings are exact: one reading decides


def safe(policy: SafetyPolicy | None = None, **sim: object) -> SafeMachine:
    policy = policy or SafetyPolicy(beam_poll_s=0.0, readback_wait_s=0.0, success=EXACT)
    return SafeMachine(FermiSim(**sim), max_step=500.0, policy=policy)


def test_cancel_restores_the_start_setting() -> None:
    machine = safe()
    start = machine.current_command()
    with pytest.raises(KeyboardInterrupt), machine.run() as run:
        machine.write_actuators(start + 400)
        machine.write_actuators(start + 800)
        raise KeyboardInterrupt
    assert run.state == "aborted" and run.aborted_with == "restore_start"
    np.testing.assert_allclose(machine.inner.setting, start)


def test_go_to_best_and_hold() -> None:
    machine = safe(SafetyPolicy(on_abort="go_to_best", beam_poll_s=0.0, success=EXACT))
    start = machine.current_command()
    with machine.run():
        machine.read_objective()  # at the reference: I = 1, the best there is
        machine.write_actuators(start + 500)
        machine.read_objective()
        machine.abort("operator")
    np.testing.assert_allclose(machine.inner.setting, start)
    held = safe(SafetyPolicy(on_abort="hold"))
    with held.run():
        held.write_actuators(start + 300)
        held.abort("operator")
    np.testing.assert_allclose(held.inner.setting, start + 300)


def test_a_run_that_ends_leaves_the_machine_as_found_unless_another_had_it() -> None:
    machine = safe()
    start = machine.current_command()
    with machine.run() as run:
        machine.write_actuators(start + 400)
        machine.write_actuators(start + 800)
        machine.leave_as_found()
    assert run.state == "finished" and run.left_with == "restore_start"
    np.testing.assert_allclose(machine.inner.setting, start)
    best = safe(SafetyPolicy(on_end="go_to_best", beam_poll_s=0.0, success=EXACT))
    with best.run() as run:
        best.write_actuators(start + 300)
        best.read_objective()  # the best reading of this run: 300 counts away from the reference
        best.write_actuators(start + 700)
        best.read_objective()
        best.leave_as_found()
    assert run.left_with == "go_to_best"
    np.testing.assert_allclose(best.inner.setting, start + 300)
    for stays, kwargs in ((safe(SafetyPolicy(on_end="stay", success=EXACT)), {}), (safe(), {"moved_by": "a fault"})):
        with stays.run() as run:
            stays.write_actuators(start + 400)
            stays.leave_as_found(**kwargs)
        assert run.left_with is not None and run.left_with.startswith("stay")
        np.testing.assert_allclose(stays.inner.setting, start + 400)
    lent = safe()
    with lent.run() as run:
        lent.write_actuators(start + 400)
        lent.adopt_current()  # a pre-empting correction had the machine: its result is not this run's to undo
        lent.leave_as_found()
    assert run.left_with == "stay: another run had the machine during this one"
    np.testing.assert_allclose(lent.inner.setting, start + 400)


def test_beam_loss_pauses_and_resumes_and_the_step_is_not_learnable() -> None:
    config = FermiSimConfig(name="s")
    env = make_env(config)
    states: list[tuple[str, str | None]] = []
    env.machine.state_listeners.append(lambda state, reason: states.append((state, reason)))
    env.reset(seed=1)
    env.machine.inner.inject_beam_loss(3)  # type: ignore[attr-defined]
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert info["paused"] and not info["learnable"]
    assert states[0] == ("paused", "fermi-sim: no beam") and states[-1] == ("running", None)
    _, _, _, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert not info["paused"] and info["learnable"]


def test_beam_that_never_returns_aborts_and_restores() -> None:
    machine = safe(SafetyPolicy(beam_wait_timeout_s=0.05, beam_poll_s=0.01))
    start = machine.current_command()
    with machine.run() as run:
        machine.write_actuators(start + 500)
        machine.inner.inject_beam_loss(10**9)  # type: ignore[attr-defined]
        with pytest.raises(RunAborted, match="no beam"):
            machine.read_objective()
    assert run.state == "aborted"
    np.testing.assert_allclose(machine.inner.setting, start)


def test_intensity_below_the_floor_aborts() -> None:
    machine = safe(SafetyPolicy(floor=0.5, beam_poll_s=0.0, success=EXACT))
    start = machine.current_command()
    with pytest.raises(RunAborted, match="floor"), machine.run():
        machine.read_objective()
        for _ in range(10):
            machine.write_actuators(machine.current_command() + 500)
            machine.read_objective()
    np.testing.assert_allclose(machine.inner.setting, start)


def test_stale_readbacks_are_counted() -> None:
    config = FermiSimConfig(name="s", sim={"lag": 0.5, "seed": 3})
    env = make_env(config)
    env.reset(seed=3)
    stale = env.machine.readback.stale  # the reset's own write may have left one
    for _ in range(40):
        _, _, _, _, info = env.step(env.action_space.sample())
        stale += info["readback_stale"]
    stats = env.machine.readback
    assert stats.stale == stale and 5 < stale < 35
    assert stats.unresolved == stale  # a simulated stale read-back lasts until the next write


def test_dial_in_goes_back_to_the_best() -> None:
    machine = safe()
    start = machine.current_command()
    with machine.run():
        machine.read_objective()
        machine.write_actuators(start + 500)
        final = machine.read_objective()
        report = machine.dial_in(final)
    assert report.moved_to_best and report.final_intensity == pytest.approx(1.0)
    np.testing.assert_allclose(report.final_setting, start)


def test_hostile_requests_never_leave_the_limits() -> None:
    machine = SafeMachine(FermiSim(), limits=[(130000, 132000)] * 4, max_step=500.0)
    rng = np.random.default_rng(0)
    for _ in range(50):
        before = machine.current_command()
        machine.write_actuators(rng.normal(0, 1e7, size=4))
        after = machine.inner.setting
        assert np.all(after >= 130000) and np.all(after <= 132000)
        assert np.all(np.abs(after - before) <= 500 + 0.5)


def test_window_around_the_current_setting() -> None:
    machine = open_machine(FermiSimConfig(name="s"))
    machine.move_to(REFERENCE + 1000)
    window = run_window(machine, "current", REFERENCE.tolist(), 3000.0)
    np.testing.assert_allclose(window.to_raw(np.full(4, 0.5)), REFERENCE + 1000)
    config = FermiSimConfig.model_validate({"name": "s", "window": "current", "on_abort": "hold", "floor": 0.2})
    assert config.window_mode == "current" and config.safety_policy().floor == 0.2



def test_a_read_back_one_write_behind_lets_a_ramp_go_on_a_step_from_where_it_places_the_machine() -> None:
    """FERMI's stale read-backs return the previous command, in bursts (the twin: 30 %, ~4 writes). Anchored
    only on read-backs that agree with the last command, a burst held three axes asked to ramp at the last
    read-back that agreed while a fourth made small moves (so no read-back ever agreed): the FERMI twin's
    policies sat at zero intensity for up to 8 writes. One write behind still says where the machine was:
    the ramp goes on, and no write is ever more than a step from the machine's latest read-back."""
    machine = safe(lag=0.95, lag_persistence=0.95, seed=0)  # stale 95 % of the time, in long bursts
    step = machine.max_step
    start = machine.current_command()
    ask = np.array([5.0, 5.0, 5.0, 0.3]) * step  # three axes far, one a small move each write
    for _ in range(8):
        before = np.asarray(machine.inner.read_actuators(), dtype=np.float64)
        machine.write_actuators(machine.current_command() + ask)
        assert np.all(np.abs(machine.last_command - before) <= step + machine.policy.readback_tolerance + 1e-9)
    assert machine.readback.stale >= 6  # the read-back really lagged
    ramped = ((machine.last_command - start) / step)[:3]
    assert np.all(ramped >= 3.9)  # a step per two writes (anchored on agreeing read-backs only: ~1)
