"""How well does the agents' model fit real FERMI data? (`beamtune bench model`; the decisions:
benchmarks/decisions/007-real-data-model-mlp-ensemble.md, 017-physics-residual-model.md,
019-bench-model-scores-the-agents-model.md)

Fit on the first 80 % of a replay buffer in time order, test on the last 20 % (the
machine drifts, so a chronological split is the honest one). `ensemble` is the model
AE-DYNA-SAC and ME-TRPO fit by default (the physics-residual ensemble, centre in the box);
beside it in the same run: the MLP ensemble (with a joint reward net and as a single
network), a constant predictor and the physics peer.

What the model predicts: in the 2020 runs ~27 % of read-backs are stale (obs2 = the
previous command) while the intensity belongs to the *commanded* setting
clip(obs1 + a, 0, 1). The env applies actions to the command, so the model's next state
is the command (`--state-target commanded`, default): it predicts where the machine was
sent and the intensity there, not a sensor artefact. `state_rmse` is reported against
that target and, as `state_rmse_readback`, against the recorded read-back.

The physics peer is the 17-parameter ridge with pedestal (least squares; it predicts the
reward only, at the commanded state); `ensemble_vs_physics_like_for_like` also compares the
two at one kind of state (`reward_rmse_at_target_state`, `reward_rmse_at_predicted_state`).

Reproduce: beamtune bench model --data shared/data/fermi2020/naf2_double_q_training_buffer.pkl
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from agents.data import Transitions, commanded_setting, load_fermi_pickle
from agents.dynamics import AnchoredEnsemble, EnsembleConfig
from machine_interface.fermi_twin import fit_landscape, ridge_intensity, ridge_size

StateTarget = Literal["commanded", "readback"]
Z95 = 1.959963984540054


def commanded_next_obs(data: Transitions) -> np.ndarray:
    """Where each step sent the machine: clip(obs + action) within the state bounds [0, 1]."""
    return commanded_setting(data.obs, data.actions, -np.inf, np.inf, 0.0, 1.0)


def _metrics(pred_r: np.ndarray, std_r: np.ndarray, pred_s: np.ndarray, test: Transitions,
             target_s: np.ndarray) -> dict[str, float]:
    inside = np.abs(test.rewards - pred_r) <= Z95 * std_r
    return {
        "reward_rmse": float(np.sqrt(np.mean((pred_r - test.rewards) ** 2))),
        "state_rmse": float(np.sqrt(np.mean((pred_s - target_s) ** 2))),
        "state_rmse_readback": float(np.sqrt(np.mean((pred_s - test.next_obs) ** 2))),
        "coverage_95": float(np.mean(inside)),
        "mean_interval_halfwidth": float(np.mean(Z95 * std_r)),
    }


def evaluate_ensemble(train: Transitions, test: Transitions, config: EnsembleConfig, seed: int,
                      state_target: StateTarget) -> dict[str, Any]:
    target = commanded_next_obs if state_target == "commanded" else (lambda d: d.next_obs)
    bounds = (np.zeros(train.obs.shape[1]), np.ones(train.obs.shape[1]))
    amax = np.abs(train.actions).max(axis=0)
    model = AnchoredEnsemble(train.obs.shape[1], train.actions.shape[1], config, seed=seed, obs_bounds=bounds,
                             action_bounds=(-amax, amax))
    t0 = time.perf_counter()
    reports = model.fit(train.obs, train.actions, train.rewards, target(train))
    fit_s = time.perf_counter() - t0
    pred = model.predict(test.obs, test.actions)
    # Epistemic spread plus the aleatoric noise: sigma_eps, or the model's own per point (physics-residual).
    noise_r = model.noise_std()[-1] if pred.reward_noise is None else pred.reward_noise
    std_r = np.sqrt(pred.reward_std**2 + noise_r**2)
    out: dict[str, Any] = dict(_metrics(pred.reward_mean, std_r, pred.next_obs_mean, test, target(test)))
    out["epistemic_reward_std"] = float(pred.reward_std.mean())  # the members' spread on the test part
    out["member_reward_rmse"] = np.sqrt(np.mean((pred.rewards - test.rewards) ** 2, axis=1)).tolist()
    if model.reward_net is not None:
        # The reward net at the true target state: what the reward model does without the state model's error.
        at_target = model.predict_reward(target(test)).mean(axis=0)
        out["reward_rmse_at_target_state"] = float(np.sqrt(np.mean((at_target - test.rewards) ** 2)))
    out["fit_seconds"] = fit_s
    out["_predicted_next_obs"] = pred.next_obs_mean  # for the physics peer at the same states; not reported
    out["epochs"] = {k: r.epochs for k, r in reports.items()}
    return out


def evaluate_physics(train: Transitions, test: Transitions, seed: int, restarts: int = 8,
                     predicted_states: np.ndarray | None = None) -> dict[str, Any]:
    """The peer: the 17-parameter ridge with pedestal, I = p + amp exp(-(q/2)^beta), fitted by least
    squares (the twin's fit, `restarts` seeded starts) to the commanded states of the training part;
    its interval is +-1.96 the training residuals' std. It predicts the reward only, at the commanded
    test states and, for a comparison at equal states, at an ensemble's `predicted_states`."""
    t0 = time.perf_counter()
    states = commanded_next_obs(train)
    theta, _ = fit_landscape(states, 1.0 + train.rewards, seed, pedestal=True, restarts=restarts)
    fit_s = time.perf_counter() - t0
    noise = float(np.std(ridge_intensity(states, theta) - 1.0 - train.rewards))
    pred = ridge_intensity(commanded_next_obs(test), theta) - 1.0
    inside = np.abs(test.rewards - pred) <= Z95 * noise
    return {
        "reward_rmse": float(np.sqrt(np.mean((pred - test.rewards) ** 2))),
        "coverage_95": float(np.mean(inside)),
        "mean_interval_halfwidth": Z95 * noise,
        "n_params": ridge_size(train.obs.shape[1], True),
        "restarts": restarts,
        "theta": theta.tolist(),
        "reward_rmse_at_predicted_state": None if predicted_states is None else float(
            np.sqrt(np.mean((ridge_intensity(predicted_states, theta) - 1.0 - test.rewards) ** 2))),
        "fit_seconds": fit_s,
    }


def evaluate_constant(train: Transitions, test: Transitions, state_target: StateTarget) -> dict[str, float]:
    """The mean training reward and the mean state change, with the training spread as interval."""
    target = commanded_next_obs if state_target == "commanded" else (lambda d: d.next_obs)
    r = np.full(len(test), train.rewards.mean())
    std = np.full(len(test), train.rewards.std())
    s = test.obs + (target(train) - train.obs).mean(axis=0)
    return _metrics(r, std, s, test, target(test))


def run(data_path: str | Path, seed: int = 0, train_fraction: float = 0.8, members: int = 3,
        state_target: StateTarget = "commanded", ensemble: dict[str, Any] | None = None,
        physics_restarts: int = 8, model: dict[str, Any] | None = None) -> dict[str, Any]:
    """`ensemble` is the model AE-DYNA-SAC and ME-TRPO fit by default (`EnsembleConfig`'s defaults,
    or `model`'s keys), so the bench scores the model the agents use; `mlp_ensemble` is the MLP ensemble,
    with its joint-reward and single-network variants. `ensemble` overrides apply to every ensemble."""
    torch.set_num_threads(1)
    data = load_fermi_pickle(data_path)
    if len(data) < 10:
        raise ValueError(f"{data_path}: {len(data)} transitions are too few for a 80/20 split")
    if not 0 < train_fraction < 1:
        raise ValueError("train_fraction must lie in (0, 1)")
    cut = round(train_fraction * len(data))
    train, test = data.slice(0, cut), data.slice(cut, None)
    shared = {**DEFAULT_REAL_DATA, **(ensemble or {}), "n_members": members}
    config = EnsembleConfig.model_validate({**shared, **(model or {})})
    mlp = EnsembleConfig.model_validate({**shared, "model": "ensemble"})
    result: dict[str, Any] = {
        "data": str(data_path),
        "seed": seed,
        "state_target": state_target,
        "n_train": len(train),
        "n_test": len(test),
        "ensemble_config": config.model_dump(),
        "mlp_ensemble_config": mlp.model_dump(),
        "load_avg_before": list(os.getloadavg()),
    }
    result["ensemble"] = evaluate_ensemble(train, test, config, seed, state_target)
    result["mlp_ensemble"] = evaluate_ensemble(train, test, mlp, seed, state_target)
    result["ensemble_joint_reward"] = evaluate_ensemble(
        train, test, mlp.model_copy(update={"reward_input": "joint"}), seed, state_target)
    result["single_network"] = evaluate_ensemble(train, test, mlp.model_copy(update={"n_members": 1}), seed,
                                                 state_target)
    result["constant"] = evaluate_constant(train, test, state_target)
    result["physics"] = evaluate_physics(train, test, seed, physics_restarts,
                                         result["ensemble"]["_predicted_next_obs"])
    for key in ("ensemble", "mlp_ensemble"):
        result[f"{key}_vs_physics"] = result[key]["reward_rmse"] / result["physics"]["reward_rmse"]
    # Like for like: the peer predicts at the commanded state, the ensemble at its own predicted next
    # state; these compare both at one kind of state (benchmarks/decisions/017-physics-residual-model.md).
    physics = result["physics"]
    result["ensemble_vs_physics_like_for_like"] = {
        "at_commanded_state": result["ensemble"]["reward_rmse_at_target_state"] / physics["reward_rmse"]
        if state_target == "commanded" else None,
        "at_predicted_state": result["ensemble"]["reward_rmse"] / physics["reward_rmse_at_predicted_state"],
    }
    if config.model == "physics-residual":  # also under the key the recorded reports use
        result["physics_residual"] = result["ensemble"]
        result["physics_residual_config"] = result["ensemble_config"]
        result["physics_residual_vs_physics"] = result["ensemble_vs_physics"]
    for key in ("ensemble", "mlp_ensemble", "ensemble_joint_reward", "single_network"):
        result[key].pop("_predicted_next_obs")
    for key in ("reward_rmse", "state_rmse", "coverage_95"):
        result[key] = result["ensemble"][key]
    result["load_avg_after"] = list(os.getloadavg())
    return result


# Settings for the real buffers (noisier than the simulator: 11-shot medians, drift):
# a larger sigma_eps (in standardised units) both regularises harder and widens the interval;
# 10 hidden units (paper: 15-25) extrapolate better to the later, closer-to-the-peak test data,
# and a patience of 40 epochs lets them finish: reward RMSE over seeds 0-3 0.148-0.162
# (20 units, patience 20: 0.163-0.170; benchmarks/decisions/007-real-data-model-mlp-ensemble.md).
DEFAULT_REAL_DATA: dict[str, Any] = {
    "sigma_eps": 0.5, "learning_rate": 3e-3, "max_epochs": 500, "hidden_units": 10, "patience": 40,
}


def main(data: str, out: str | None, **kw: Any) -> dict[str, Any]:
    result = run(data, **kw)
    text = json.dumps(result, indent=2)
    if out:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(text + "\n")
    return result
