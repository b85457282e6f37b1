"""The gymnasium contract of MachineEnv and the safety layer beneath it."""

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from stable_baselines3.common.env_checker import check_env as sb3_check_env

import machine_interface
from machine_interface import FERMI_ENV_ID, FermiSim, LimitViolation, SafeMachine, Window
from machine_interface.config import FermiSimConfig, make_env
from machine_interface.fermi_sim import REFERENCE


@pytest.fixture
def env():
    return make_env(FermiSimConfig(name="fermi-sim"))


def test_registered_env_passes_gymnasium_and_sb3_checkers():
    made = gym.make(FERMI_ENV_ID, noise=0.05, lag=0.3, seed=1)
    check_env(made.unwrapped)
    sb3_check_env(made.unwrapped, warn=False)
    assert made.spec is not None and made.spec.max_episode_steps == 10
    assert isinstance(made.unwrapped, machine_interface.MachineEnv)
    assert made.unwrapped.machine.inner.options.noise == 0.05


def test_spaces(env):
    assert env.observation_space.dtype == np.float32
    assert env.observation_space.shape == (4,)
    np.testing.assert_allclose(env.action_space.high, 1 / 12, rtol=1e-6)
    np.testing.assert_allclose(env.action_space.low, -1 / 12, rtol=1e-6)


def test_reset_to_given_state_and_reward_at_the_reference(env):
    obs, info = env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    np.testing.assert_allclose(obs, 0.5)
    assert info["intensity"] == pytest.approx(1.0)
    assert info["raw_actuators"] == REFERENCE.tolist()
    _, reward, terminated, truncated, info = env.step(np.zeros(4, dtype=np.float32))
    assert reward == pytest.approx(0.0)
    assert terminated and not truncated and info["success"]


def test_reward_is_minus_one_minus_intensity(env):
    env.reset(options={"state": [0.3, 0.6, 0.5, 0.5]})
    _, reward, terminated, _, info = env.step(np.zeros(4, dtype=np.float32))
    assert reward == pytest.approx(-(1.0 - info["intensity"]))
    assert terminated == (info["intensity"] > 0.95)


def test_actions_outside_the_box_are_clipped(env):
    env.reset(options={"state": [0.5, 0.5, 0.5, 0.5]})
    obs, *_ = env.step(np.array([1.0, -1.0, 0.01, 0.0], dtype=np.float32))
    np.testing.assert_allclose(obs, [0.5 + 1 / 12, 0.5 - 1 / 12, 0.51, 0.5], atol=2e-4)


def test_state_is_clipped_to_the_unit_box(env):
    env.reset(options={"state": [0.02, 0.98, 0.5, 0.5]})
    obs, *_ = env.step(np.array([-1 / 12, 1 / 12, 0, 0], dtype=np.float32))
    np.testing.assert_allclose(obs[:2], [0.0, 1.0], atol=1e-6)


def test_truncation_at_max_episode_steps():
    env = make_env(FermiSimConfig(name="fermi-sim"), max_episode_steps=3)
    env.reset(options={"state": [0.0, 0.0, 0.0, 0.0]})
    flags = [env.step(np.zeros(4, dtype=np.float32))[2:4] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]


def test_truncation_when_made_by_id():
    env = gym.make(FERMI_ENV_ID, max_episode_steps=2)
    env.reset(seed=0, options={"state": [0.0] * 4})
    assert env.step(np.zeros(4, dtype=np.float32))[3] is False
    assert env.step(np.zeros(4, dtype=np.float32))[3] is True


def test_from_current_writes_nothing(env):
    env.reset(options={"state": [0.2, 0.4, 0.6, 0.8]})
    writes = env.machine.inner.writes
    obs, _ = env.reset(options={"from_current": True})
    assert env.machine.inner.writes == writes
    np.testing.assert_allclose(obs, [0.2, 0.4, 0.6, 0.8], atol=2e-4)


def test_random_reset_is_uniform_and_seeded(env):
    first = env.reset(seed=5)[0]
    again = env.reset(seed=5)[0]
    np.testing.assert_array_equal(first, again)
    starts = np.array([env.reset()[0] for _ in range(300)])
    assert starts.min() < 0.05 and starts.max() > 0.95
    assert abs(starts.mean() - 0.5) < 0.05


def test_same_seed_gives_identical_trajectories_with_noise_and_lag():
    def trajectory(seed: int) -> list:
        env = gym.make(FERMI_ENV_ID, noise=0.03, lag=0.3, frozen=0.05, seed=seed)
        env.action_space.seed(seed)
        obs, _ = env.reset(seed=seed)
        out = [obs.tolist()]
        for _ in range(20):
            obs, reward, terminated, truncated, _ = env.step(env.action_space.sample())
            out.append((obs.tolist(), reward))
            if terminated or truncated:
                obs, _ = env.reset()
        return out

    assert trajectory(7) == trajectory(7)
    assert trajectory(7) != trajectory(8)


def test_info_carries_intensity_raw_actuators_and_success(env):
    _, info = env.reset(seed=0)
    for key in ("intensity", "raw_actuators", "success", "true_intensity", "commanded_raw"):
        assert key in info


def test_noisy_env_reports_true_and_measured_intensity():
    env = gym.make(FERMI_ENV_ID, noise=0.03, seed=0).unwrapped
    _, info = env.reset(options={"state": [0.5] * 4})
    assert info["true_intensity"] == pytest.approx(1.0)
    assert info["intensity"] != info["true_intensity"]


def test_lag_makes_the_observation_stale_but_not_the_command():
    env = gym.make(FERMI_ENV_ID, lag=0.5, seed=0).unwrapped
    env.reset(options={"state": [0.5] * 4})
    stale = 0
    for _ in range(40):
        _obs, _, _, _, info = env.step(np.full(4, 0.005, dtype=np.float32))
        if not np.allclose(info["raw_actuators"], info["commanded_raw"], atol=1):
            stale += 1
    assert stale > 5
    # Commands accumulate on the commanded setting, not on the stale read-back.
    np.testing.assert_allclose(env.commanded_state, 0.5 + 40 * 0.005, atol=1e-3)


@pytest.mark.parametrize(
    "options, message",
    [
        ({"state": [0.5, 0.5]}, "4 finite"),
        ({"stat": 1}, "unknown reset"),
        ({"state": [0.5] * 4, "from_current": True}, "exclude"),
    ],
)
def test_bad_reset_options(env, options, message):
    with pytest.raises(ValueError, match=message):
        env.reset(options=options)


def test_safety_layer_clips_limits_and_step_and_ramps_large_moves():
    sim = FermiSim()
    safe = SafeMachine(sim, limits=[(130000, 132000)] * 4, max_step=500)
    safe.write_actuators(REFERENCE + 10_000)  # a hostile request
    assert sim.setting.tolist() == (REFERENCE + 500).tolist()
    assert safe.clipped_writes == 1
    writes = safe.move_to(REFERENCE + 100_000)
    assert sim.setting.tolist() == [132000.0] * 4
    assert writes == 1  # 131572 -> 132000 is within one step
    assert safe.move_to(np.full(4, 130000.0)) == 4
    seen = []
    safe.listeners.append(lambda old, new: seen.append((old.tolist(), new.tolist())))
    safe.write_actuators(np.full(4, 130100.0))
    assert seen == [([130000.0] * 4, [130100.0] * 4)]
    with pytest.raises(LimitViolation):
        safe.write_actuators(np.array([np.nan, 0, 0, 0]))
    with pytest.raises(LimitViolation):
        safe.write_actuators(np.zeros(3))


def test_window_round_trip():
    window = Window(REFERENCE, 3000)
    np.testing.assert_allclose(window.to_raw([0, 0.5, 1, 0.25]), [128072, 131072, 134072, 129572])
    s = np.random.default_rng(0).uniform(size=4)
    np.testing.assert_allclose(window.to_state(window.to_raw(s)), s)
