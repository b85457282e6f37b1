"""The simulator's physics against hand-computed values, and every option and fault."""

import itertools

import numpy as np
import pytest

from machine_interface import BeamUnavailable, FermiSim, FermiSimOptions, ReadTimeout, WriteRejected
from machine_interface.fermi_sim import REFERENCE, RESPONSE_MATRIX, SPOT_SIGMA, fermi_intensity


def test_intensity_is_one_at_the_reference():
    assert fermi_intensity(REFERENCE) == pytest.approx(1.0)
    sim = FermiSim()
    sim.write_actuators(REFERENCE)
    assert sim.read_objective().value == pytest.approx(1.0)


def test_intensity_matches_hand_computed_gaussian():
    offset = np.array([100.0, 0.0, 0.0, 0.0])
    d = RESPONSE_MATRIX @ offset
    expected = np.exp(-(d[0] ** 2 + d[1] ** 2) / (2 * SPOT_SIGMA**2)) * np.exp(
        -(d[2] ** 2 + d[3] ** 2) / (2 * SPOT_SIGMA**2)
    )
    assert fermi_intensity(REFERENCE + offset) == pytest.approx(expected, rel=1e-12)
    assert 0.0 < expected < 1.0


def test_intensity_is_zero_when_a_spot_leaves_a_screen():
    # Actuator 3 moves only screen 2 (column 3 of R): |d_2| = 2.163e-5 * 5000 = 0.108 > 0.1.
    raw = REFERENCE + np.array([0.0, 0.0, 5000.0, 0.0])
    assert abs(RESPONSE_MATRIX[2] @ (raw - REFERENCE)) > 0.1
    assert fermi_intensity(raw) == 0.0
    # Just inside the screen the intensity is small but not zero.
    assert fermi_intensity(REFERENCE + np.array([0.0, 0.0, 4000.0, 0.0])) > 0.0


def test_fall_off_is_symmetric():
    rng = np.random.default_rng(0)
    for _ in range(10):
        offset = rng.uniform(-3000, 3000, size=4)
        assert fermi_intensity(REFERENCE + offset) == pytest.approx(fermi_intensity(REFERENCE - offset), rel=1e-12)


def test_plateau_and_success_fractions_on_uniform_starts():
    # DESIGN.md: 0.27 % of uniform starts are above 95 %, 19.8 % have I exactly 0.
    s = np.random.default_rng(1).uniform(0, 1, size=(200_000, 4))
    intensity = fermi_intensity(REFERENCE - 3000 + 6000 * s)
    assert np.mean(intensity == 0.0) == pytest.approx(0.198, abs=0.005)
    assert np.mean(intensity > 0.95) == pytest.approx(0.0027, abs=0.001)


def test_writes_are_integer_counts_within_range():
    sim = FermiSim()
    sim.write_actuators(np.array([1.4, 262144.0 + 9, -5.0, 131072.6]))
    assert sim.read_actuators().tolist() == [1.0, 262144.0, 0.0, 131073.0]


def test_noise_is_seeded_and_matches_the_requested_level():
    def readings(seed: int) -> np.ndarray:
        sim = FermiSim(noise=0.03, seed=seed)
        sim.write_actuators(REFERENCE)
        return np.array([sim.read_objective().value for _ in range(2000)])

    a, b = readings(3), readings(3)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, readings(4))
    assert np.std(a) == pytest.approx(0.03, rel=0.1)  # sigma of the 25-shot median near the optimum
    assert np.max(a) > 1.0  # readings above the reference occur, as on the real machine


def test_noise_floor_gives_slightly_negative_readings_far_from_the_optimum():
    sim = FermiSim(noise=0.03, seed=0)
    sim.write_actuators(REFERENCE + np.array([0, 0, 6000, 0]))
    values = np.array([sim.read_objective().value for _ in range(500)])
    assert values.min() < 0.0
    assert np.std(values) == pytest.approx(3e-4, rel=0.15)


def test_shots_are_reported_and_value_is_their_median():
    sim = FermiSim(noise=0.03, shots=11, seed=0)
    reading = sim.read_objective()
    assert len(reading.shots) == 11
    assert reading.value == pytest.approx(float(np.median(reading.shots)))
    assert reading.true_value == pytest.approx(1.0)


def test_lag_returns_the_previous_command_in_bursts_at_the_requested_rate():
    sim = FermiSim(lag=0.3, seed=0)
    stale, previous_stale, bursts = [], [], 0
    for k in range(5000):
        command = REFERENCE + np.array([k % 7, 0, 0, 0])
        before = sim.setting
        sim.write_actuators(command)
        readback = sim.read_actuators()
        is_stale = bool(np.array_equal(readback, before) and not np.array_equal(before, sim.setting))
        stale.append(is_stale)
        if k and stale[-2]:
            previous_stale.append(is_stale)
        bursts += int(is_stale and k > 0 and stale[-2])
    assert np.mean(stale) == pytest.approx(0.3, abs=0.04)
    assert np.mean(previous_stale) == pytest.approx(0.6, abs=0.06)  # bursts, as in July 2020
    assert bursts > 0


def test_lag_does_not_change_the_intensity_of_the_commanded_state():
    sim = FermiSim(lag=0.5, seed=0)
    for k in range(50):
        command = REFERENCE + np.array([50.0 * k, 0, 0, 0])
        sim.write_actuators(command)
        assert sim.read_objective().value == pytest.approx(fermi_intensity(command))


def test_frozen_readings_repeat_the_last_value():
    sim = FermiSim(frozen=0.5, noise=0.03, seed=0)
    values = [sim.read_objective().value for _ in range(400)]
    repeats = np.mean([a == b for a, b in itertools.pairwise(values)])
    assert repeats == pytest.approx(0.5, abs=0.08)


def test_readback_noise():
    sim = FermiSim(readback_noise=5.0, seed=0)
    diffs = np.array([sim.read_actuators() - sim.setting for _ in range(500)])
    assert np.std(diffs) == pytest.approx(5.0, rel=0.1)


def test_drift_moves_the_optimum_and_peak_as_a_random_walk():
    sim = FermiSim(drift=10.0, peak_drift=0.01, seed=0)
    for _ in range(400):
        sim.write_actuators(REFERENCE)
    moved = sim.optimum_raw - REFERENCE
    assert 50 < np.linalg.norm(moved) < 1000  # ~ 10 * sqrt(400) * 2 for 4 axes
    assert sim.peak != 1.0
    assert sim.read_objective().value < 1.0 or sim.peak > 1.0


def test_settle_delay(monkeypatch):
    slept = []
    monkeypatch.setattr("machine_interface.fermi_sim.time.sleep", slept.append)
    FermiSim(settle_s=1.25).write_actuators(REFERENCE)
    assert slept == [1.25]


def test_injected_beam_loss_lasts_k_events():
    sim = FermiSim()
    sim.inject_beam_loss(3)
    with pytest.raises(BeamUnavailable):
        sim.read_objective()
    assert [sim.beam_available() for _ in range(4)] == [False, False, False, True]
    assert sim.read_objective().value == pytest.approx(1.0)


def test_random_beam_loss():
    sim = FermiSim(beam_loss_prob=0.2, beam_loss_steps=2, seed=0)
    lost = 0
    for _ in range(200):
        sim.write_actuators(REFERENCE)
        try:
            sim.read_objective()
        except BeamUnavailable:
            lost += 1
    assert 20 < lost < 120


def test_injected_read_timeouts_and_write_rejections():
    sim = FermiSim()
    sim.inject_read_timeouts(2)
    with pytest.raises(ReadTimeout):
        sim.read_objective()
    with pytest.raises(ReadTimeout):
        sim.read_actuators()
    assert sim.read_objective().value == pytest.approx(1.0)
    sim.inject_write_rejections(1)
    with pytest.raises(WriteRejected):
        sim.write_actuators(REFERENCE + 100)
    assert sim.setting.tolist() == REFERENCE.tolist()  # a rejected write changes nothing
    sim.write_actuators(REFERENCE + 100)
    assert sim.setting.tolist() == (REFERENCE + 100).tolist()


def test_random_faults_are_seeded():
    def pattern(seed: int) -> list[bool]:
        sim = FermiSim(read_timeout_prob=0.3, seed=seed)
        out = []
        for _ in range(50):
            try:
                sim.read_objective()
                out.append(True)
            except ReadTimeout:
                out.append(False)
        return out

    assert pattern(1) == pattern(1)
    assert 5 < pattern(1).count(False) < 30


@pytest.mark.parametrize(
    "kwargs, field",
    [
        ({"noise": -0.1}, "noise"),
        ({"lag": 1.0}, "lag"),
        ({"frozen": 2}, "frozen"),
        ({"shots": 0}, "shots"),
        ({"nosie": 0.1}, "nosie"),
    ],
)
def test_invalid_options_name_the_field(kwargs, field):
    with pytest.raises(ValueError, match=field):
        FermiSimOptions(**kwargs)
