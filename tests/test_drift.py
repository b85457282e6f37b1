"""Drift of the landscape on a simulated clock (machine_interface.drift), in the simulator and the twin."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from machine_interface.config import get_machine_config, open_machine
from machine_interface.drift import KNOT_S, REGIMES, WRITE_S, ClockDriftOptions, drift_rates, reading_seconds
from machine_interface.fermi_sim import REFERENCE, FermiSim, FermiSimOptions
from machine_interface.fermi_twin import FermiTwin, FermiTwinOptions
from machine_interface.shared import SharedMachine, State

HOUR = 3600.0
PROBES = REFERENCE + np.random.default_rng(7).uniform(-1500, 1500, size=(40, 4))


def _twin(**kw: Any) -> FermiTwin:
    return FermiTwin(FermiTwinOptions(noise=False, lag=False, frozen=False, readback_noise=False, **kw))


def _sim(**kw: Any) -> FermiSim:
    return FermiSim(FermiSimOptions(**kw))


MAKERS: dict[str, Callable[..., Any]] = {"twin": _twin, "sim": _sim}


def _landscape(machine: Any) -> np.ndarray:
    return np.array([machine.true_intensity(raw) for raw in PROBES])


class MemoryStore:
    """A StateStore in memory: what the service's SQL row does, for two openers in one process."""

    def __init__(self) -> None:
        self.states: dict[str, State] = {}

    def transact(self, machine: str, body: Any) -> Any:
        state, result = body(self.states.get(machine))
        self.states[machine] = state
        return result


def test_timing_of_a_step_is_fermis() -> None:
    # 0.5 s + 0.02 s x shots + 0.25 s per write + reading: 1.25 s for 25 shots, split 0.5 / 0.75
    assert WRITE_S + reading_seconds(25) == pytest.approx(1.25)
    sim = _sim(seed=0)
    sim.write_actuators(REFERENCE + 100)
    assert sim.clock_s == pytest.approx(0.5)
    sim.read_objective()
    assert sim.clock_s == pytest.approx(1.25)
    sim.read_actuators()
    sim.advance_clock(10.0)
    assert sim.clock_s == pytest.approx(11.25)
    twin = _twin(seed=0)  # the twin's readings are July's 11 shots
    twin.write_actuators(REFERENCE + 100)
    twin.read_objective()
    assert twin.clock_s == pytest.approx(0.5 + 0.02 * 11 + 0.25)
    with pytest.raises(ValueError):
        twin.advance_clock(-1.0)
    sim.reseed(0)
    assert sim.clock_s == 0.0


@pytest.mark.parametrize("kind", ["twin", "sim"])
@pytest.mark.parametrize("regime", ["day", "month"])
def test_landscape_moves_with_the_clock_and_not_without_it(kind: str, regime: str) -> None:
    machine = MAKERS[kind](seed=3, drift_regime=regime)
    start = _landscape(machine)
    for _ in range(5):  # looking at the truth (an oracle's view) takes no machine time
        machine.true_intensity()
    assert np.array_equal(_landscape(machine), start)
    machine.advance_clock(8 * HOUR)
    later = _landscape(machine)
    assert np.max(np.abs(later - start)) > 0.05
    still = MAKERS[kind](seed=3)  # regime none: the clock runs, the landscape stays
    before = _landscape(still)
    still.advance_clock(8 * HOUR)
    assert np.array_equal(_landscape(still), before)


@pytest.mark.parametrize("kind", ["twin", "sim"])
def test_drift_is_seeded_and_a_function_of_the_clock_alone(kind: str) -> None:
    a = MAKERS[kind](seed=11, drift_regime="month")
    b = MAKERS[kind](seed=11, drift_regime="month")
    c = MAKERS[kind](seed=12, drift_regime="month")
    # a gets there by writes, readings and idle time; b in one jump: the same landscape
    for i in range(20):
        a.write_actuators(REFERENCE + 50 * i)
        a.read_objective()
        a.advance_clock(37.3)
    b.advance_clock(a.clock_s)
    c.advance_clock(a.clock_s)
    assert np.array_equal(_landscape(a), _landscape(b))
    assert not np.array_equal(_landscape(a), _landscape(c))
    # and between knots of the walk, linearly: no jump at a knot
    a.advance_clock(KNOT_S - 1e-6)
    left = _landscape(a)
    a.advance_clock(2e-6)
    assert np.max(np.abs(_landscape(a) - left)) < 1e-4


def test_reading_true_value_follows_the_drifted_landscape() -> None:
    twin = _twin(seed=5, drift_regime="month")
    twin.write_actuators(REFERENCE)
    twin.advance_clock(12 * HOUR)
    expected = twin.true_intensity()
    reading = twin.read_objective()
    assert reading.true_value == pytest.approx(expected)
    assert reading.value == pytest.approx(expected)  # no noise: the reading is the truth
    assert expected != pytest.approx(_twin(seed=5).true_intensity(REFERENCE))


@pytest.mark.parametrize("kind", ["twin", "sim"])
def test_regime_none_is_todays_machine_exactly(kind: str) -> None:
    """Same readings, read-backs and true values, step for step, with the clock running."""
    noisy: dict[str, dict[str, Any]] = {"twin": {}, "sim": {"noise": 0.05, "lag": 0.3, "drift": 5.0}}
    maker = FermiTwin if kind == "twin" else FermiSim
    options = FermiTwinOptions if kind == "twin" else FermiSimOptions
    old, new = maker(options(seed=2, **noisy[kind])), maker(options(seed=2, drift_regime="none", **noisy[kind]))
    new.advance_clock(5 * HOUR)
    for i in range(30):
        target = REFERENCE + 300 * np.sin(np.arange(4) + i)
        old.write_actuators(target)
        new.write_actuators(target)
        assert np.array_equal(old.read_actuators(), new.read_actuators())
        assert old.read_objective() == new.read_objective()


def test_explicit_rates_override_the_preset() -> None:
    assert drift_rates("day", rotation=5.0) == REGIMES["day"].model_copy(update={"rotation": 5.0})
    assert ClockDriftOptions(drift_regime="none", drift_peak_per_sqrt_h=0.1).clock_drift_rates().peak == 0.1
    only_rotation = _twin(seed=1, drift_rotation_deg_per_h=30.0)  # a rate alone drifts the regime "none"
    start = _landscape(only_rotation)
    only_rotation.advance_clock(HOUR)
    assert not np.array_equal(_landscape(only_rotation), start)
    with pytest.raises(ValueError):
        FermiTwinOptions(drift_regime="year")  # type: ignore[arg-type]


def test_month_turns_the_ridge_40_degrees_in_a_day() -> None:
    twin = _twin(seed=0, drift_regime="month")
    drift = twin._clock_drift(twin.params.matrix())
    assert drift is not None
    _, rotation, _, _ = drift.frame(24 * HOUR, np.asarray(twin.params.center))
    assert np.degrees(np.arccos(np.clip((np.trace(rotation) - 2) / 2, -1, 1))) == pytest.approx(40.0)


@pytest.mark.parametrize("kind", ["twin", "sim"])
def test_clock_is_shared_across_two_openers(kind: str) -> None:
    store = MemoryStore()
    maker = MAKERS[kind]
    first = SharedMachine("m", maker(seed=4, drift_regime="day"), store)
    second = SharedMachine("m", maker(seed=99, drift_regime="day"), store)  # its own seed is not used: the state is
    first.write_actuators(REFERENCE + 200)
    first.read_objective()
    second.advance_clock(2 * HOUR)
    step = 0.5 + 0.02 * (11 if kind == "twin" else 25) + 0.25
    assert first.clock_s == pytest.approx(second.clock_s) == pytest.approx(2 * HOUR + step)
    assert first.true_intensity() == pytest.approx(second.true_intensity())
    alone = maker(seed=4, drift_regime="day")
    alone.write_actuators(REFERENCE + 200)
    alone.read_objective()
    alone.advance_clock(2 * HOUR)
    assert first.clock_s == pytest.approx(alone.clock_s)
    assert second.true_intensity() == pytest.approx(alone.true_intensity())
    first.reseed(7)  # a shared reseed restarts the noise only: the clock and the drift stay
    assert second.clock_s == pytest.approx(alone.clock_s)


def test_builtin_drifting_entries_open_and_drift() -> None:
    for name in ("fermi-twin-day", "fermi-twin-month", "fermi-sim-day"):
        machine = open_machine(get_machine_config(name))
        inner = machine.inner
        before = inner.true_intensity(REFERENCE + 400)
        inner.advance_clock(6 * HOUR)
        assert inner.true_intensity(REFERENCE + 400) != before, name


def test_the_target_stays_reachable() -> None:
    """The peak walks inside +-3 % and the optimum inside [0.1, 0.9]: after days of month-rate drift the
    top of the landscape is still above the 95 % threshold, inside the window."""
    for seed in range(20):
        twin = _twin(seed=seed, drift_regime="month")
        drift = twin._clock_drift(twin.params.matrix())
        assert drift is not None
        for hours in (24, 100):
            optimum, _, _, peak = drift.frame(hours * HOUR, np.asarray(twin.params.center))
            assert np.exp(-0.03) - 1e-12 <= peak <= np.exp(0.03) + 1e-12
            assert np.all((optimum >= 0.1) & (optimum <= 0.9))
            twin.clock_s = hours * HOUR
            top = (optimum - 0.5) * 2 * twin.params.half_range + np.asarray(twin.params.reference)
            assert twin.true_intensity(top) > 0.95
