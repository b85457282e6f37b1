"""Oracles, classical optimisers, the verification protocol and the safe buffer loader."""

import os
import pickle

import numpy as np
import pytest

from agents.base import Progress
from agents.data import InvalidBufferError, UnsafePickleError, load_fermi_pickle
from agents.evaluation import VerificationCallback, evaluate, random_starts
from agents.optimizers import (
    OPTIMIZERS,
    correct_with_optimizer,
    correct_with_policy,
    correct_with_policy_then_optimizer,
)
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


class _StandStill:
    """Never moves: succeeds only from starts already at the target."""

    def predict(self, obs, state=None, episode_start=None, deterministic=True):
        return np.zeros(4, dtype=np.float32), state


def test_a_verification_that_stops_after_its_failures_runs_the_first_episodes_of_the_full_one(env):
    full = evaluate(_StandStill(), env, n_episodes=12, seed=3)
    failures = [i for i, e in enumerate(full.episodes) if not e.measured_success]
    assert len(failures) >= 3  # the setting of this test: standing still fails from most starts
    stopped = evaluate(_StandStill(), env, n_episodes=12, seed=3, stop_after_failures=3)
    assert len(stopped.episodes) == failures[2] + 1 < 12  # ends at its third failure
    for short, long in zip(stopped.episodes, full.episodes, strict=False):
        assert (short.initial_intensity, short.length, short.measured_success) == (
            long.initial_intensity, long.length, long.measured_success)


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
        assert result.initial_intensity == 0.0 and result.success
        # in the dark it steps toward the window's centre (the reference) until the first light
        first, second = (np.abs(np.subtract(s.state, 0.5)) for s in result.trace[:2])
        assert np.all(second <= first + 1e-9) and np.max(first - second) == pytest.approx(1 / 12, abs=1e-3)
        env.reset(options={"state": start.tolist()})
        blind = correct_with_optimizer(env, "cobyla", max_evals=300, seed=1, first_probe="random")
        assert blind.success  # seeded random probes instead of the reference find the light too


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


def test_a_policy_that_does_not_confirm_hands_over_to_the_optimiser_for_the_rest_of_the_budget(env):
    env.reset(options={"state": [0.35, 0.6, 0.55, 0.45]})
    writes, readings = env.machine.writes, env.machine.readings
    result = correct_with_policy_then_optimizer(env, _StandStill(), max_steps=80, hand_over_after=3, seed=0)
    assert result.success and result.handed_over_after == 3 and result.method == "policy+peak-model"
    assert 3 < result.steps <= 80 and [s.step for s in result.trace] == list(range(result.steps + 1))
    assert (result.writes, result.readings) == (env.machine.writes - writes, env.machine.readings - readings)
    assert result.initial_intensity < 0.95 and "the policy for 3 steps, then peak-model" in result.summary
    # a policy that confirms in time never hands over
    env.reset(options={"state": [0.1, 0.9, 0.2, 0.8]})
    direct = correct_with_policy_then_optimizer(env, TimeOptimalOracle(env), max_steps=80, hand_over_after=10)
    assert direct.success and direct.handed_over_after is None and direct.method == "policy"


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


class _ScriptedPolicy:
    def __init__(self, actions):
        self.actions = list(actions)

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        return np.asarray(self.actions.pop(0), dtype=np.float32), None


def test_correction_dials_in_to_the_best_setting_seen(env):
    env.reset(options={"state": [0.5 - 3 / 12, 0.5, 0.5, 0.5]})
    step = 1 / 12
    policy = _ScriptedPolicy([[step, 0, 0, 0], [step, 0, 0, 0], [-step, 0, 0, 0], [-step, 0, 0, 0]])
    result = correct_with_policy(env, policy, max_steps=4)
    best = max(s.intensity for s in result.trace)
    assert not result.success and result.dialed_in
    assert result.final_intensity == pytest.approx(best)
    assert result.final_intensity > result.trace[-1].intensity
    np.testing.assert_allclose(env.machine.inner.setting, result.final_setting, atol=1)


class _Exploding:
    def __init__(self):
        self.calls = 0

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        self.calls += 1
        if self.calls == 3:
            raise RuntimeError("policy crashed")
        return np.full(4, 1 / 12, dtype=np.float32), None


def test_failed_correction_restores_the_start_setting(env):
    env.reset(options={"state": [0.3, 0.3, 0.3, 0.3]})
    start = env.machine.inner.setting
    with pytest.raises(RuntimeError, match="policy crashed"):
        correct_with_policy(env, _Exploding(), max_steps=10)
    np.testing.assert_allclose(env.machine.inner.setting, start)


@pytest.mark.parametrize("solve_on", ["measured", "true"])
def test_solve_decision_uses_the_chosen_success_under_noise(solve_on):
    def noisy_env():
        return make_env(FermiSimConfig(name="fermi-sim", sim=FermiSimOptions(noise=0.03, seed=4)))

    reference_env = noisy_env()
    result = evaluate(TimeOptimalOracle(reference_env), reference_env, n_episodes=50)
    callback = VerificationCallback(noisy_env(), eval_every=1, n_episodes=50, solve_on=solve_on)
    callback(TimeOptimalOracle(callback.eval_env), Progress(steps=1, budget=1, episodes=0, last_reward=0.0))
    rate = result.measured_success_rate if solve_on == "measured" else result.success_rate
    assert (callback.steps_to_solve == 1) == (rate == 1.0)
    assert callback.curve[0][1] == result.success_rate and callback.curve[0][3] == result.measured_success_rate


def test_solve_on_must_be_known(env):
    with pytest.raises(ValueError, match="solve_on"):
        VerificationCallback(env, solve_on="hopeful")
