"""Confirmed success (machine_interface.success): the rule, its use by the env, corrections and the
floor, the machines-file table, honest machine time, and the twin's noise and reset read-backs."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from agents.optimizers import DEFAULT_METHOD, correct, correct_with_optimizer
from benchmarks import corrections
from machine_interface.config import FermiSimConfig, FermiTwinConfig, load_machines, make_env
from machine_interface.errors import ConfigError
from machine_interface.fermi_sim import REFERENCE, FermiSim, FermiSimOptions
from machine_interface.fermi_twin import FermiTwin, FermiTwinOptions
from machine_interface.hardware_sim import SimulatedHardware
from machine_interface.protocol import ObjectiveReading
from machine_interface.safety import RunAborted, SafeMachine, SafetyPolicy
from machine_interface.success import SuccessConfig, SuccessRule, new_shots

# A setting of the noise-0.03 simulator whose true intensity (0.932) is just below the threshold.
BELOW = REFERENCE + np.array([380.0, 0.0, 0.0, 0.0])


def noisy_env(seed: int = 0, **success: object):  # type: ignore[no-untyped-def]
    config = FermiSimConfig(name="s", sim=FermiSimOptions(noise=0.03, seed=seed), success=SuccessConfig(**success))
    return make_env(config)


def counting(machine: SafeMachine) -> list[int]:
    """Count the backend's own reads and writes (what really reached the machine)."""
    counts = [0, 0]
    inner = machine.inner
    read, write = inner.read_objective, inner.write_actuators

    def counted_read() -> ObjectiveReading:
        counts[0] += 1
        return read()

    def counted_write(values: np.ndarray) -> None:
        counts[1] += 1
        write(values)

    inner.read_objective = counted_read  # type: ignore[method-assign]
    inner.write_actuators = counted_write  # type: ignore[method-assign]
    return counts


def test_a_single_high_reading_no_longer_ends_an_episode() -> None:
    env = noisy_env(seed=1)
    env.reset(options={"state": env.window.to_state(BELOW).tolist()})
    assert env.machine.inner.true_intensity() == pytest.approx(0.93, abs=0.01)  # type: ignore[attr-defined]
    crossed = 0
    for step in range(1, 61):
        _, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert env.steps == step  # confirmation readings are part of the step, not extra steps
        if info["intensity"] > 0.95:
            crossed += 1
            assert info["readings"] > 1 and info["confirmation"]["outcome"] != "confirmed"
            assert not terminated and not info["success"]
        else:
            assert info["readings"] == 1 and info["confirmation"] is None
    assert crossed >= 3  # the old single-reading rule would have ended the episode each time


def test_a_truly_good_setting_is_confirmed_within_the_cap() -> None:
    env = noisy_env(seed=2)
    cap = env.machine.policy.success.max_readings
    for seed in range(5):
        env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
        env.machine.reseed(seed)
        _, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        if info["intensity"] > 0.95:
            assert terminated and info["success"] and info["confirmation"]["source"] == "shots"
            assert 2 <= info["readings"] <= 1 + cap and env.steps == 1
            assert info["true_success"]


def test_the_rule_off_keeps_the_single_reading_rule_and_says_so() -> None:
    env = noisy_env(seed=1, mode="off")
    env.reset(options={"state": env.window.to_state(BELOW).tolist()})
    for _ in range(60):
        _, _, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
        assert info["readings"] == 1
        if info["intensity"] > 0.95:
            assert terminated and info["success"] and not info["true_success"]
            break
    else:
        pytest.fail("no reading crossed the threshold")
    assert "off" in env.machine.report()["success_rule"]


def test_frozen_repeats_are_discarded_and_rolling_buffers_counted_once() -> None:
    assert new_shots((1.0, 2.0, 3.0), (2.0, 3.0, 4.0)) == (4.0,)  # shifted by one new shot
    assert new_shots((1.0, 2.0, 3.0), (1.0, 2.0, 3.0)) == ()  # frozen
    assert new_shots((1.0, 2.0, 3.0), (7.0, 8.0, 9.0)) == (7.0, 8.0, 9.0)
    frozen = ObjectiveReading(1.0, (0.9, 1.1, 1.0, 1.02))
    verdict = SuccessRule(SuccessConfig(max_frozen=3)).decide(frozen, 0.95, lambda: frozen)
    assert verdict.outcome == "undecided" and verdict.frozen == 4 and verdict.readings == 0


def test_the_test_servers_monitor_is_a_rolling_buffer() -> None:
    slow = SimulatedHardware({"noise": 0.03, "seed": 0, "shot_rate_hz": 2.0})
    first, again = slow.shots(25), slow.shots(25)
    assert first == again  # read again before a new shot: the same shots (a frozen repeat)
    fast = SimulatedHardware({"noise": 0.03, "seed": 0, "shot_rate_hz": 1e9})
    a = fast.shots(25)
    time.sleep(1e-3)
    assert not set(a) & set(fast.shots(25))
    # the shot-noise scaling: a 25-shot median spreads `noise` (relative) at the reference
    medians = []
    for _ in range(800):
        time.sleep(2e-5)
        medians.append(np.median(fast.shots(25)))
    assert np.std(medians) == pytest.approx(0.03, rel=0.15)


def test_twin_reading_spread_matches_the_fitted_noise() -> None:
    twin = FermiTwin(FermiTwinOptions(seed=0, frozen=False, lag=False))
    centre = np.asarray(twin.params.center)
    twin.write_actuators(twin._reference + (centre - 0.5) * twin._scale)
    values = np.array([twin.read_objective().value for _ in range(3000)])
    assert np.std(values) / np.mean(values) == pytest.approx(twin.params.noise, rel=0.1)  # was 11.9 % vs 7.8 %


def test_twin_replays_julys_repeated_reset_readbacks() -> None:
    twin = FermiTwin(FermiTwinOptions(seed=0, noise=False, readback_noise=False, lag=False, reset_stale=True))
    assert 0.05 < twin.params.reset_stale < 0.3
    rng = np.random.default_rng(0)
    repeats = 0
    setting = REFERENCE.copy()
    for _ in range(300):
        before = twin.setting
        twin.read_objective()  # the end of an "episode": its final state is measured
        goal = REFERENCE + rng.uniform(-3000, 3000, size=4)
        for k in range(1, 5):  # the reset: a ramp of writes without a reading between them
            setting = before + (goal - before) * k / 4
            twin.write_actuators(setting)
        twin.read_objective()  # as the env's reset: read the objective, then the actuators
        repeats += bool(np.array_equal(twin.read_actuators(), before))
        twin.write_actuators(twin.setting + 1.0)
        np.testing.assert_allclose(twin.read_actuators(), twin.setting)  # the next write refreshes it
    assert repeats / 300 == pytest.approx(twin.params.reset_stale, abs=0.06)
    plain = FermiTwin(FermiTwinOptions(seed=0, noise=False, readback_noise=False, lag=False))
    plain.read_objective()
    for k in range(1, 5):
        plain.write_actuators(REFERENCE + 400.0 * k)
    plain.read_objective()
    np.testing.assert_allclose(plain.read_actuators(), REFERENCE + 1600.0)  # off by default


def test_floor_does_not_abort_on_one_noisy_reading() -> None:
    policy = SafetyPolicy(floor=0.97, beam_poll_s=0.0)
    machine = SafeMachine(FermiSim(noise=0.03, seed=0), max_step=500.0, policy=policy)
    lows = 0
    with machine.run() as run:
        machine.read_objective()
        limit = 0.97 * (run.start_intensity or 0)
        assert limit < machine.inner.true_intensity()  # type: ignore[attr-defined]  # aborting would be wrong
        for _ in range(300):
            lows += machine.read_objective().value < limit
            if lows == 3:
                break
    assert lows >= 3 and run.state != "aborted"  # single low readings: re-read, and not confirmed
    off = SafeMachine(FermiSim(noise=0.03, seed=0), max_step=500.0,
                      policy=SafetyPolicy(floor=0.97, beam_poll_s=0.0, success=SuccessConfig(mode="off")))
    with pytest.raises(RunAborted, match="floor"), off.run():
        for _ in range(40):
            off.read_objective()


def test_a_correction_counts_its_writes_and_readings() -> None:
    env = noisy_env(seed=3)
    env.reset(options={"state": [0.4, 0.6, 0.55, 0.45]})
    counts = counting(env.machine)
    result = correct(env, DEFAULT_METHOD, max_evals=100, seed=0)
    assert (result.readings, result.writes) == tuple(counts) and result.machine_time == sum(counts)
    assert result.readings >= result.writes + 1  # one at the start, one after every write, then more
    assert result.success == result.confirmed
    assert result.summary.startswith("reached the target (confirmed by" if result.success else "did not reach")


def test_noise_free_simulator_decides_on_one_exact_reading() -> None:
    env = make_env(FermiSimConfig(name="s"))
    env.reset(options={"state": [0.35, 0.6, 0.55, 0.45]})
    counts = counting(env.machine)
    result = correct_with_optimizer(env, "cobyla", max_evals=200, seed=0)
    assert result.success and result.confirmation is not None and result.confirmation["outcome"] == "single"
    assert counts == [result.steps + 1, result.steps]  # the confirmed final reading is the dial-in's too


def test_dial_in_judges_the_best_setting_on_confirmed_readings() -> None:
    env = noisy_env(seed=4)
    env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    machine = env.machine
    with machine.run() as run:
        first = machine.read_objective()
        verdict = machine.confirm(first, 0.0)  # several readings at the reference: a confirmed estimate
        assert verdict.readings >= 2 and run.best_confirmed_setting is not None
        machine.write_actuators(REFERENCE + 500)
        lucky = ObjectiveReading(2.0)  # a single (noisy) reading far above anything confirmed
        run.best_intensity, run.best_setting = 2.0, machine.current_command()
        report = machine.dial_in(ObjectiveReading(0.5), threshold=0.95)
    assert lucky.value > verdict.estimate
    assert report.moved_to_best and np.allclose(report.final_setting, REFERENCE)


def test_machines_file_success_table_and_its_errors(tmp_path: Path) -> None:
    path = tmp_path / "m.toml"
    path.write_text('[[machines]]\nname = "a"\nbackend = "fermi_twin"\n'
                    '[machines.success]\nconfidence = 0.9\nmax_readings = 4\nwait_s = 0.5\n'
                    '[[machines]]\nname = "b"\nbackend = "fermi_sim"\n[machines.success]\nmode = "off"\n'
                    '[[machines]]\nname = "c"\nbackend = "fermi_sim"\n')
    machines = load_machines(path)
    policy = machines["a"].safety_policy().success
    assert (policy.mode, policy.confidence, policy.max_readings, policy.wait_s) == ("confirm", 0.9, 4, 0.5)
    assert machines["b"].safety_policy().success.mode == "off"
    assert machines["c"].safety_policy().success.mode == "confirm"  # on by default, for every backend
    assert machines["c"].safety_policy().success.noise == 0.0  # a noise-free simulator's readings are exact
    for table, message in (("confidence = 1.5", "success.confidence"), ("modes = 'off'", "success.modes"),
                           ("mode = 'maybe'", "success.mode")):
        path.write_text(f'[[machines]]\nname = "a"\nbackend = "fermi_sim"\n[machines.success]\n{table}\n')
        with pytest.raises(ConfigError, match=message):
            load_machines(path)


def test_bench_corrections_on_the_twin_reports_true_success() -> None:
    report = corrections.run([DEFAULT_METHOD, "cobyla"], n_starts=3, seed=0, max_evals=60, env="twin")
    assert report["env"] == "twin" and report["default_method"] == DEFAULT_METHOD
    for row in report["results"]:
        assert 0.0 <= row["false_success_rate"] <= row["measured_success_rate"] <= 1.0
        assert len(row["true_final_intensity"]) == 3 and all(t is not None for t in row["true_final_intensity"])
        assert row["median_readings"] > row["median_writes"] and row["median_machine_time"] > 0
        assert row["true_success_rate"] == np.mean([t > 0.95 for t in row["true_final_intensity"]])
    with pytest.raises(ValueError, match="twin replays"):
        corrections.run(["cobyla"], n_starts=1, env="twin", noise=0.03)


def test_twin_entry_confirms_by_default() -> None:
    env = make_env(FermiTwinConfig(name="t", twin=FermiTwinOptions(seed=0)))
    assert env.machine.policy.success.mode == "confirm" and env.machine.policy.success.noise is None


def test_every_episode_spends_the_error_afresh_so_late_episodes_still_confirm_at_the_peak() -> None:
    """The bound's error is spent per correction (an env episode), not over a machine's life: a
    long-lived env (a training, a verification of 50 episodes) confirms at the peak as often in its
    60th episode as in its first. Spent over all episodes, the 60th attempt's bound cleared nothing."""
    env = make_env(FermiTwinConfig(name="twin", twin=FermiTwinOptions(seed=4, lag=False, reset_stale=False)))
    twin = env.machine.inner
    assert isinstance(twin, FermiTwin)
    peak = np.asarray(twin.params.center)
    confirmed = []
    for k in range(60):
        env.reset(options={"state": (peak + (0.004 if k % 2 else -0.004)).tolist()})  # a write: a new setting
        for _ in range(4):  # stay near the peak, as a policy there does: each step is an attempt
            _, _, terminated, _, info = env.step(np.zeros(4, np.float32))
            if terminated:
                break
        confirmed.append(bool(info["success"]))
    assert env.machine.run_record is not None and env.machine.run_record.confirmations > 60
    assert np.mean(confirmed[:30]) >= 0.8 and np.mean(confirmed[30:]) >= 0.8, confirmed
