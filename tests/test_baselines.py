"""Oracles, classical optimisers, the verification protocol and the safe buffer loader."""

import os
import pickle

import numpy as np
import pytest

from agents.base import Progress
from agents.data import InvalidBufferError, UnsafePickleError, load_fermi_pickle
from agents.evaluation import VerificationCallback, evaluate, random_starts
from agents.optimizers import OPTIMIZERS, correct_with_optimizer, correct_with_policy
from agents.oracles import StraightLineOracle, TimeOptimalOracle
from machine_interface.config import FermiSimConfig, make_env
from machine_interface.fermi_sim import FermiSimOptions


@pytest.fixture
def env():
    return make_env(FermiSimConfig(name="fermi-sim"))


def test_time_optimal_oracle_is_the_limit_and_beats_the_straight_line(env):
    fast = evaluate(TimeOptimalOracle(env), env, n_episodes=200, seed=0)
    straight = evaluate(StraightLineOracle(env), env, n_episodes=200, seed=0)
    assert fast.success_rate == 1.0 and straight.success_rate == 1.0
    # DESIGN.md reference figures: 3.49 +- 1.17 and 4.16 +- 1.20 (max 6)
    assert fast.mean_episode_length == pytest.approx(3.49, abs=0.2)
    assert straight.mean_episode_length == pytest.approx(4.16, abs=0.25)
    assert max(e.length for e in straight.episodes) <= 6
    assert all(f.length <= s.length for f, s in zip(fast.episodes, straight.episodes, strict=True))


def test_oracles_follow_a_drifting_optimum():
    env = make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(drift=30.0, seed=0)))
    result = evaluate(TimeOptimalOracle(env), env, n_episodes=20, seed=1)
    assert result.success_rate >= 0.9


def test_oracle_needs_the_simulator():
    with pytest.raises(TypeError):
        TimeOptimalOracle(object())


@pytest.mark.parametrize("method", OPTIMIZERS)
def test_optimisers_correct_from_the_current_setting(env, method):
    env.reset(options={"state": [0.35, 0.6, 0.55, 0.45]})
    writes_before = env.machine.inner.writes
    result = correct_with_optimizer(env, method, max_evals=200, seed=0)
    assert result.success and result.final_intensity > 0.95
    assert result.steps == env.machine.inner.writes - writes_before  # every evaluation is one write
    assert result.initial_intensity < 0.95
    assert result.trace[0].step == 0 and len(result.trace) == result.steps + 1
    steps = np.diff(np.array([s.state for s in result.trace]), axis=0)
    assert np.all(np.abs(steps) <= 1 / 12 + 1e-6)  # each evaluation is one clipped step


def test_optimiser_escapes_the_zero_plateau(env):
    starts = random_starts(300, 0)
    from machine_interface.fermi_sim import fermi_intensity

    plateau = [s for s in starts if fermi_intensity(env.window.to_raw(s)) == 0.0][:3]
    assert plateau
    for start in plateau:
        env.reset(options={"state": start.tolist()})
        result = correct_with_optimizer(env, "cobyla", max_evals=300, seed=1)
        assert result.initial_intensity == 0.0
        assert result.success and result.restarts >= 1


def test_optimiser_stops_at_the_evaluation_budget(env):
    env.reset(options={"state": [0.0, 1.0, 0.0, 1.0]})
    result = correct_with_optimizer(env, "nelder-mead", max_evals=7, seed=0)
    assert not result.success and result.steps == 7


def test_optimiser_rejects_unknown_method_and_budget(env):
    with pytest.raises(ValueError, match="unknown optimiser"):
        correct_with_optimizer(env, "gradient-descent")
    with pytest.raises(ValueError, match="max_evals"):
        correct_with_optimizer(env, "cobyla", max_evals=0)


def test_correction_restores_the_env_horizon(env):
    env.reset(options={"state": [0.4] * 4})
    correct_with_optimizer(env, "cobyla", max_evals=30)
    assert env.max_episode_steps == 10
    correct_with_policy(env, StraightLineOracle(env), max_steps=10)
    assert env.max_episode_steps == 10


def test_policy_correction_stops_at_success(env):
    env.reset(options={"state": [0.1, 0.9, 0.2, 0.8]})
    result = correct_with_policy(env, TimeOptimalOracle(env), max_steps=10)
    assert result.success and 3 <= result.steps <= 6


def test_verification_callback_records_curve_and_steps_to_solve(env):
    callback = VerificationCallback(make_env(FermiSimConfig(name="fermi-sim")), eval_every=2, n_episodes=5)
    oracle = TimeOptimalOracle(callback.eval_env)
    assert callback(oracle, Progress(steps=1, budget=10, episodes=0, last_reward=0.0))
    assert callback.curve == []
    assert not callback(oracle, Progress(steps=2, budget=10, episodes=0, last_reward=0.0))  # solved: stop
    assert callback.steps_to_solve == 2 and callback.curve[0][:2] == (2, 1.0)


class _Evil:
    def __reduce__(self):
        return (os.system, ("touch /tmp/beamtune-pwned",))


def test_real_fermi_buffer_loads_and_malicious_pickle_is_rejected(fermi_training_buffer):
    buffer = load_fermi_pickle(fermi_training_buffer)
    assert len(buffer) == 938 and buffer.obs.shape == (938, 4)
    assert np.all(np.abs(buffer.actions) <= 1 / 12 + 1e-9)
    with pytest.raises(UnsafePickleError, match=r"posix\.system|os\.system"):
        load_fermi_pickle(pickle.dumps({"obs1": _Evil()}))
    assert not os.path.exists("/tmp/beamtune-pwned")
    with pytest.raises(InvalidBufferError, match="missing key"):
        load_fermi_pickle(pickle.dumps({"obs1": np.zeros((2, 4))}))
    with pytest.raises(InvalidBufferError, match="readable"):
        load_fermi_pickle(b"not a pickle")
