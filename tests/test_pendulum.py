"""The appendix Pendulum-v1 benchmark: noisy observations, the JSON record, the CLI."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from benchmarks.pendulum import make_pendulum, run_pendulum_benchmark


def test_observation_noise_is_added_and_seeded() -> None:
    clean, _ = make_pendulum(0.0, seed=3).reset(seed=7)
    noisy_a, _ = make_pendulum(0.05, seed=3).reset(seed=7)
    noisy_b, _ = make_pendulum(0.05, seed=3).reset(seed=7)
    assert np.array_equal(noisy_a, noisy_b) and not np.allclose(clean, noisy_a)
    assert np.abs(noisy_a - clean).max() < 0.5


@pytest.mark.slow
def test_pendulum_benchmark_record(tmp_path: Path) -> None:
    torch.set_num_threads(1)
    params = {"hidden_sizes": [16], "warmup_steps": 20}
    result = run_pendulum_benchmark("naf2", [0], budget=60, eval_every=30, params=params)
    (run,) = result["per_seed"]
    assert [c[0] for c in run["learning_curve"]] == [30, 60]
    assert run["steps_to_solve"] is None and result["median_steps_to_solve"] is None  # 60 steps cannot swing up
    assert result["params"]["gamma"] == 0.99 and result["params"]["warmup_steps"] == 20
    from beamtune_cli import app

    out = tmp_path / "p.json"
    cli = CliRunner().invoke(app, ["bench", "pendulum", "--budget", "40", "--eval-every", "20", "--param",
                                   "hidden_sizes=[16]", "--param", "warmup_steps=10", "--json", str(out)])
    assert cli.exit_code == 0, cli.output
    assert json.loads(out.read_text())["per_seed"][0]["learning_curve"][-1][0] == 40


@pytest.mark.slow
def test_pendulum_runs_ae_dyna_with_its_own_settings_and_rejects_unknown_algorithms() -> None:
    torch.set_num_threads(1)
    params = {"initial_steps": 30, "batch_steps": 30, "epoch_steps": 200, "max_epochs": 1, "learning_starts": 50,
              "ensemble": {"model": "ensemble", "reward_input": "joint", "max_epochs": 20}}
    result = run_pendulum_benchmark("ae-dyna-sac", [0], budget=60, eval_every=60, params=params)
    assert result["params"]["terminate_above"] is None and result["params"]["horizon"] == 20
    assert result["per_seed"][0]["learning_curve"][0][0] == 60
    with pytest.raises(ValueError, match="no Pendulum settings for 'sb3-td3'"):
        run_pendulum_benchmark("sb3-td3", [0], budget=10)
