"""The FERMI twin: the fit recovers known landscapes; the committed twin is a valid gymnasium env."""

from __future__ import annotations

import json
import os
import pickle
import subprocess
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import machine_interface
from machine_interface.config import FermiTwinConfig, get_machine_config, make_env
from machine_interface.fermi_twin import DEFAULT_PARAMS, FermiTwin, FermiTwinOptions, TwinParams, fit_twin
from tests.control_systems import REPO, toml_file


def synthetic(seed: int = 0, n: int = 400) -> tuple[TwinParams, tuple[np.ndarray, ...]]:
    """A known twin: two stiff directions (sigma 0.1, 0.15) and two flat ones, rotated."""
    rng = np.random.default_rng(seed)
    rotation, _ = np.linalg.qr(rng.normal(size=(4, 4)))
    matrix = rotation @ np.diag([1 / 0.1**2, 1 / 0.15**2, 1 / 0.8**2, 1 / 1.5**2]) @ rotation.T
    truth = TwinParams(amp=0.97, beta=1.7, center=[0.45, 0.6, 0.55, 0.5], A=matrix.tolist())
    # Starts near the top as well as anywhere, as an agent's data would be.
    obs = np.vstack([rng.uniform(0, 1, (n // 2, 4)), np.clip(rng.normal(truth.center, 0.12, (n - n // 2, 4)), 0, 1)])
    actions = rng.uniform(-1 / 12, 1 / 12, obs.shape)
    states = np.clip(obs + actions, 0, 1)
    intensity = truth.intensity(states) + rng.normal(0, 0.02, len(states))
    next_obs = np.where(rng.random((len(states), 1)) < 0.3, obs, states)  # stale read-backs
    return truth, (obs, actions, next_obs, intensity)


def test_fit_recovers_known_parameters() -> None:
    truth, data = synthetic()
    params, report = fit_twin(*data, seed=0)
    assert params.amp == pytest.approx(truth.amp, rel=0.05)
    assert params.beta == pytest.approx(truth.beta, rel=0.15)
    stiff_fit, _ = params.sigmas()
    stiff_true, directions = truth.sigmas()
    assert stiff_fit[:2] == pytest.approx(stiff_true[:2], rel=0.1)
    # The centre is pinned along the stiff directions (along the flat ones any point on the ridge will do).
    offset = np.asarray(params.center) - np.asarray(truth.center)
    assert np.abs(np.asarray(directions[:2]) @ offset).max() < 0.02
    assert report["held_out"]["random"]["r2_test"] > 0.95
    assert report["imperfections"]["lag"] == pytest.approx(0.3, abs=0.06)


def test_committed_twin_matches_the_known_facts_of_july_2020() -> None:
    params = TwinParams.load(DEFAULT_PARAMS)
    report = json.loads(DEFAULT_PARAMS.read_text())["report"]
    sigmas, _ = params.sigmas()
    assert 1.5 < params.beta < 2.5 and 0.9 < params.amp < 1.2
    assert max(sigmas[:2]) < 0.2 and min(sigmas[2:]) > 0.5  # a ridge: two stiff, two almost flat
    assert report["held_out"]["random"]["r2_test"] > 0.85 and report["held_out"]["chronological"]["r2_test"] > 0.85
    assert params.intensity(np.full(4, 0.5)) > 0.95  # the expert setting sits on the flat top
    assert 0.25 < params.lag < 0.35


def test_committed_twin_passes_check_env_and_registers() -> None:
    assert machine_interface.FERMI_TWIN_ENV_ID == "beamtune/FermiSeedLaserTwin-v0"
    env = gym.make("beamtune/FermiSeedLaserTwin-v0", seed=3)
    check_env(env.unwrapped)
    obs, _ = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert get_machine_config("fermi-2020-twin").backend == "fermi_twin"


def test_twin_reward_belongs_to_the_commanded_state() -> None:
    env = make_env(FermiTwinConfig(name="t", twin=FermiTwinOptions(noise=False, frozen=False, seed=0)))
    env.reset(seed=0, options={"state": [0.3, 0.3, 0.3, 0.3]})
    env.action_space.seed(0)
    machine = env.machine.inner
    assert isinstance(machine, FermiTwin)
    stale_seen = False
    for _ in range(60):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        commanded = machine.to_state(machine.setting)  # what was sent, in integer piezo counts
        np.testing.assert_allclose(commanded, env.commanded_state, atol=1 / 6000)
        assert 1 + float(reward) == pytest.approx(float(machine.params.intensity(commanded)))
        if info["readback_stale"]:
            stale_seen = True
            assert not np.allclose(obs, commanded, atol=1e-3)  # the observation lags; the reward does not
        if terminated or truncated:
            env.reset()
    assert stale_seen


def beamtune(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-c", "from beamtune_cli import main; main()", *args],
        cwd=REPO, capture_output=True, text=True, timeout=120, env={**os.environ, "PYTHONPATH": str(REPO)},
    )


@pytest.mark.slow
def test_twin_fit_command_and_a_machines_entry_pointing_at_its_file(tmp_path: Path) -> None:
    _, (obs, actions, next_obs, intensity) = synthetic(seed=1, n=300)
    buffer = tmp_path / "lab_day.pkl"
    buffer.write_bytes(pickle.dumps({"obs1": obs, "acts": actions, "rews": intensity - 1, "obs2": next_obs,
                                     "done": np.zeros(len(obs))}))
    params_file = tmp_path / "lab_twin.json"
    out = beamtune("twin", "fit", str(buffer), "--out", str(params_file), "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["held_out"]["chronological"]["r2_test"] > 0.9
    machines = toml_file(tmp_path / "m.toml", [{"name": "lab-twin", "backend": "fermi_twin",
                                                "twin": {"params": str(params_file), "noise": False}}])
    out = beamtune("--machines", str(machines), "correct", "lab-twin", "--local", "--json")
    assert out.returncode == 0, out.stderr
    assert json.loads(out.stdout)["success"]


@pytest.mark.parametrize("content, message", [(None, "no such data file"), (b"\x80\x04cos\nsystem\n.", "refusing")])
def test_twin_fit_bad_input_is_one_line(
    tmp_path: Path, content: bytes | None, message: str, monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from beamtune_cli import main

    path = tmp_path / "bad.pkl"
    if content is not None:
        path.write_bytes(content)
    monkeypatch.setattr(sys, "argv", ["beamtune", "twin", "fit", str(path), "--out", str(tmp_path / "p.json")])
    with pytest.raises(SystemExit) as exit_info:
        main()
    err = capsys.readouterr().err
    assert exit_info.value.code == 2 and message in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "p.json").exists()


def test_example_machines_file_is_valid() -> None:
    from machine_interface.config import load_machines

    machines = load_machines(REPO / "machines.example.toml")
    assert {m.backend for m in machines.values()} == {"tango", "epics", "fermi_twin"}
    assert machines["fermi-tango"].safety_policy().beam_settle_s == 60.0
