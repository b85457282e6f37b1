"""The physics fit, the physics-residual dynamics model and `bench model`'s physics peer."""

from __future__ import annotations

import pickle
from pathlib import Path

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from agents.ae_dyna import AEDynaConfig
from agents.dynamics import AnchoredEnsemble, BatchedMLP, EnsembleConfig, RidgeResidual, bootstrap_ridges, torch_ridge
from beamtune_cli.app import app
from benchmarks import model_fit
from machine_interface.fermi_twin import _pack, fit_landscape, ridge_intensity, ridge_size

UNIT = (np.zeros(4), np.ones(4))
STEP = (-np.ones(4) / 12, np.ones(4) / 12)


def known_ridge(pedestal: float = 0.05, center: tuple[float, ...] = (0.45, 0.6, 0.55, 0.5)) -> np.ndarray:
    """A ridge with two stiff directions (sigma 0.1, 0.15) and two flat ones, rotated; with a pedestal."""
    rotation, _ = np.linalg.qr(np.random.default_rng(7).normal(size=(4, 4)))
    matrix = rotation @ np.diag([1 / 0.1**2, 1 / 0.15**2, 1 / 0.8**2, 1 / 1.5**2]) @ rotation.T
    return np.r_[_pack(0.97, 1.7, np.asarray(center), matrix), pedestal]


def transitions(theta: np.ndarray, n: int = 300, noise: float = 0.02, seed: int = 0) -> tuple[np.ndarray, ...]:
    """FERMI-like data: starts anywhere and near the top, steps of at most 1/12, reward = I - 1."""
    rng = np.random.default_rng(seed)
    obs = np.vstack([rng.uniform(0, 1, (n // 2, 4)), np.clip(rng.normal(theta[2:6], 0.12, (n - n // 2, 4)), 0, 1)])
    actions = rng.uniform(-1 / 12, 1 / 12, obs.shape)
    next_obs = np.clip(obs + actions, 0, 1)
    rewards = ridge_intensity(next_obs, theta) - 1.0 + rng.normal(0, noise, n)
    return obs, actions, rewards, next_obs


def residual_model(seed: int = 0, **kw: object) -> AnchoredEnsemble:
    settings: dict[str, object] = {"max_epochs": 15, "hidden_units": 4, "residual_units": 4, **kw}
    config = EnsembleConfig.model_validate({"n_members": 3, "model": "physics-residual", **settings})
    return AnchoredEnsemble(4, 4, config, seed=seed, obs_bounds=UNIT, action_bounds=STEP)


def test_physics_fit_recovers_known_parameters_with_pedestal() -> None:
    truth = known_ridge(pedestal=0.05)
    _, _, rewards, states = transitions(truth, n=400)
    theta, _ = fit_landscape(states, rewards + 1.0, seed=0, pedestal=True, restarts=6)
    assert len(theta) == ridge_size(4, True) == 17
    assert theta[0] == pytest.approx(0.97, rel=0.05)  # amp
    assert np.exp(theta[1]) == pytest.approx(1.7, rel=0.15)  # beta
    assert theta[-1] == pytest.approx(0.05, abs=0.01)  # the pedestal
    probe = np.random.default_rng(1).uniform(0, 1, (500, 4))
    assert np.sqrt(np.mean((ridge_intensity(probe, theta) - ridge_intensity(probe, truth)) ** 2)) < 0.01


@pytest.mark.slow
def test_the_centre_can_be_kept_in_the_box_where_data_that_missed_the_peak_puts_it_outside() -> None:
    truth = known_ridge()
    box = (np.zeros(4), np.ones(4))
    # 40 readings in one corner, far below the peak: the free fit's centre leaves the box
    rng = np.random.default_rng(0)
    states = rng.uniform(0, 0.2, (40, 4))
    intensity = ridge_intensity(states, truth) + rng.normal(0, 0.02, 40)
    free, _ = fit_landscape(states, intensity, 0, pedestal=True, restarts=5)
    kept, _ = fit_landscape(states, intensity, 0, pedestal=True, restarts=5, center_bounds=box)
    assert np.any((free[2:6] < 0) | (free[2:6] > 1))
    assert np.all((kept[2:6] >= 0) & (kept[2:6] <= 1))
    _, _, rewards, states = transitions(truth, n=400)  # data that covers the peak: the bound changes nothing
    free, free_cost = fit_landscape(states, rewards + 1.0, seed=0, pedestal=True, restarts=6)
    kept, kept_cost = fit_landscape(states, rewards + 1.0, seed=0, pedestal=True, restarts=6, center_bounds=box)
    assert np.all((free[2:6] > 0) & (free[2:6] < 1))
    assert kept_cost == pytest.approx(free_cost, rel=1e-3)
    np.testing.assert_allclose(ridge_intensity(states, kept), ridge_intensity(states, free), atol=5e-3)


@pytest.mark.slow
def test_the_model_keeps_its_prior_centre_in_the_observation_box_when_told() -> None:
    model = residual_model(ridge_center_in_box=True, heteroscedastic=False)  # one fit, not three
    rng = np.random.default_rng(0)  # the corner of the test above: far from the peak
    next_obs = rng.uniform(0, 0.2, (40, 4))
    actions = rng.uniform(-1 / 12, 1 / 12, next_obs.shape)
    rewards = ridge_intensity(next_obs, known_ridge()) - 1.0 + rng.normal(0, 0.02, 40)
    model.fit(np.clip(next_obs - actions, 0, 1), actions, rewards, next_obs)
    assert isinstance(model.reward_net, RidgeResidual)
    centres = model.reward_net.start_theta.numpy()[:, 2:6]
    assert np.all((centres >= 0) & (centres <= 1))


def test_physics_fit_needs_five_starts_and_the_twin_fit_has_no_pedestal() -> None:
    _, _, rewards, states = transitions(known_ridge(pedestal=0.0), n=100)
    with pytest.raises(ValueError, match="at least 5"):
        fit_landscape(states, rewards + 1.0, restarts=4)
    theta, _ = fit_landscape(states, rewards + 1.0)
    assert len(theta) == ridge_size(4, False) == 16


def test_torch_ridge_is_the_numpy_ridge() -> None:
    rng = np.random.default_rng(3)
    thetas = np.stack([known_ridge(0.02), known_ridge(-0.01, (0.3, 0.7, 0.4, 0.6))])
    s = rng.uniform(0, 1, (2, 50, 4))
    got = torch_ridge(torch.as_tensor(s), torch.as_tensor(thetas)).numpy()
    want = np.stack([ridge_intensity(s[j], thetas[j]) for j in range(2)])
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12)


def test_the_default_model_is_the_ridge_the_mlp_ensemble_is_chosen_and_physics_residual_needs_next_state() -> None:
    model = AnchoredEnsemble(4, 4, EnsembleConfig(model="ensemble"), seed=0, obs_bounds=UNIT, action_bounds=STEP)
    assert (EnsembleConfig().model, EnsembleConfig().ridge_center_in_box) == ("physics-residual", True)
    assert isinstance(model.reward_net, BatchedMLP)
    assert isinstance(residual_model().reward_net, RidgeResidual)
    with pytest.raises(ValueError, match="next_state"):
        EnsembleConfig(model="physics-residual", reward_input="joint")


def test_members_are_anchored_around_the_refitted_prior_and_differ() -> None:
    truth = known_ridge()
    model = residual_model()
    model.fit(*transitions(truth, n=150))
    net = model.reward_net
    assert isinstance(net, RidgeResidual)
    anchors, prior_std = net.anchor_theta.numpy(), net.theta_std.numpy()
    starts = net.start_theta.numpy()
    prior = starts[0].copy()  # a copy: the buffer is refilled at the next fit
    # Every member starts at the refitted prior and is anchored at it plus its own fixed draw of prior stds.
    np.testing.assert_allclose(starts, np.broadcast_to(prior, starts.shape))
    np.testing.assert_allclose(anchors, prior + net.z.numpy() * prior_std)
    assert np.abs(prior[[0, -1]] - (truth[[0, -1]] - [0, 1])).max() < 0.05  # amp, pedestal (reward = I - 1)
    assert len({tuple(a) for a in np.round(anchors, 6)}) == 3
    obs, actions, _, next_obs = transitions(truth, seed=5)
    with torch.no_grad():  # the reward head at the true next state (the few-epoch state net aside)
        x = torch.as_tensor(model._obs_inputs(next_obs), dtype=torch.float32).expand(3, -1, -1)
        rewards = net(x).numpy()[..., 0] * model.y_std[-1] + model.y_mean[-1]
    assert rewards.std(axis=0).mean() > 1e-4  # members differ
    assert np.sqrt(np.mean((rewards.mean(axis=0) - (ridge_intensity(next_obs, truth) - 1)) ** 2)) < 0.03
    pred = model.predict(obs, actions)
    assert pred.reward_noise is not None and pred.reward_noise.shape == (len(obs),)
    # A re-train on data from a ridge that moved refits the prior: the anchors follow.
    moved = known_ridge(center=(0.3, 0.7, 0.4, 0.6))
    model.fit(*transitions(moved, n=150))
    new_prior = net.start_theta.numpy()[0]
    assert np.abs(new_prior - prior).max() > 0.05
    np.testing.assert_allclose(net.anchor_theta.numpy(), new_prior + net.z.numpy() * net.theta_std.numpy())


def test_anchor_penalty_pulls_the_ridges_toward_their_anchors() -> None:
    data = transitions(known_ridge(), n=100)

    def distance(sigma_eps: float) -> float:
        """Squared distance, in prior stds, of the fitted ridges from their anchors (it starts at |z|^2)."""
        model = residual_model(sigma_eps=sigma_eps, residual_units=0, ridge_prior_scale=1.0, max_epochs=30,
                               patience=30)
        model.fit(*data)
        net = model.reward_net
        assert isinstance(net, RidgeResidual)
        with torch.no_grad():
            return float(((net.theta - net.anchor_theta) / net.theta_std).pow(2).sum())

    # A larger sigma_eps (Gamma = sigma_eps^2 / sigma_prior^2) holds the members closer to their anchors.
    assert distance(2.0) < 0.5 * distance(1e-3)


def test_anchor_penalty_is_zero_at_the_anchors_and_its_gradient_points_to_them() -> None:
    model = residual_model(residual_units=4)
    model.fit(*transitions(known_ridge(), n=60))
    net = model.reward_net
    assert isinstance(net, RidgeResidual) and net.residual is not None
    net.reset_to_anchors()  # the ridges start at the prior fit, the residual nets at their anchors
    with torch.no_grad():
        net.theta.copy_(net.anchor_theta)
    assert float(net.anchor_penalty().detach().abs().max()) == 0.0
    with torch.no_grad():
        net.theta.add_(0.1 * net.theta_std)
    before = net.anchor_penalty().detach().clone()
    assert bool((before > 0).all())
    net.anchor_penalty().sum().backward()
    with torch.no_grad():
        assert net.theta.grad is not None
        net.theta.sub_(1e-3 * net.theta_std**2 * net.theta.grad)
    assert bool((net.anchor_penalty().detach() < before).all())


def test_physics_residual_state_round_trip() -> None:
    model = residual_model()
    obs, actions, rewards, next_obs = transitions(known_ridge(), n=60)
    model.fit(obs, actions, rewards, next_obs)
    other = residual_model(seed=9)
    other.load_state_dict(model.state_dict())
    np.testing.assert_allclose(other.predict(obs, actions).rewards, model.predict(obs, actions).rewards, rtol=1e-6)


def test_bootstrap_members_agree_where_the_data_pins_the_peak_and_disagree_where_it_does_not() -> None:
    truth = known_ridge()
    near_peak = np.clip(truth[2:6] + np.random.default_rng(1).uniform(-0.1, 0.1, (200, 4)), 0, 1)

    def disagreement(thetas: np.ndarray) -> float:
        """The members' std of the intensity around the true peak, averaged."""
        return float(np.mean(np.std([ridge_intensity(near_peak, theta) for theta in thetas], axis=0)))

    _, _, rewards, states = transitions(truth, n=150)
    covered = bootstrap_ridges(states, rewards, np.ones(150), 3, np.random.default_rng(0), restarts=5)
    _, _, rewards, states = transitions(truth, n=600)
    dim = ridge_intensity(states, truth) < 0.3  # only the dim flanks: the top is never read
    missed = bootstrap_ridges(states[dim], rewards[dim], np.ones(int(dim.sum())), 3, np.random.default_rng(0),
                              restarts=5)
    assert disagreement(covered) < 0.01 < 0.05 < disagreement(missed)


def test_bootstrap_members_are_anchored_at_and_start_from_their_own_fits() -> None:
    model = residual_model(ridge_members="bootstrap", heteroscedastic=False)
    model.fit(*transitions(known_ridge(), n=150))
    net = model.reward_net
    assert isinstance(net, RidgeResidual)
    starts = net.start_theta.numpy()
    np.testing.assert_allclose(net.anchor_theta.numpy(), starts)
    assert len({tuple(theta) for theta in np.round(starts, 6)}) == 3  # three resamples, three fits


def test_a_model_saved_before_members_had_their_own_starts_loads() -> None:
    model = residual_model()
    model.fit(*transitions(known_ridge(), n=60))
    state = model.state_dict()
    reward = dict(state["reward"])  # type: ignore[call-overload]
    reward["start_theta"] = reward["start_theta"][0].clone()  # one (size,) start for all members
    other = residual_model(seed=9)
    other.load_state_dict({**state, "reward": reward})
    assert isinstance(other.reward_net, RidgeResidual)
    assert isinstance(model.reward_net, RidgeResidual)
    np.testing.assert_allclose(other.reward_net.start_theta.numpy(), model.reward_net.start_theta.numpy())


def fermi_buffer(tmp_path: Path, n: int = 80) -> Path:
    obs, actions, rewards, next_obs = transitions(known_ridge(), n=n, noise=0.02)
    order = np.random.default_rng(0).permutation(n)
    buffer = {"obs1": obs[order], "acts": actions[order], "rews": rewards[order], "obs2": next_obs[order],
              "done": np.zeros(n)}
    path = tmp_path / "buffer.pkl"
    path.write_bytes(pickle.dumps(buffer))
    return path


def test_bench_model_scores_the_agents_model_beside_the_physics_peer(tmp_path: Path) -> None:
    path = fermi_buffer(tmp_path)
    report = model_fit.run(path, ensemble={"max_epochs": 10, "patience": 5})
    physics = report["physics"]
    assert physics["n_params"] == 17 and physics["restarts"] >= 5
    assert physics["reward_rmse"] < 0.04  # the peer is the true model class: near the 0.02 noise
    assert 0.8 <= physics["coverage_95"] <= 1.0
    # The headline model is the one the agents fit by default, not the MLP ensemble beside it.
    assert report["ensemble_config"]["model"] == AEDynaConfig().ensemble.model == "physics-residual"
    assert report["ensemble_config"]["ridge_center_in_box"] is True
    assert report["mlp_ensemble_config"]["model"] == "ensemble"
    assert report["reward_rmse"] == report["ensemble"]["reward_rmse"]
    assert report["ensemble_vs_physics"] == pytest.approx(report["ensemble"]["reward_rmse"] / physics["reward_rmse"])
    assert report["mlp_ensemble_vs_physics"] == pytest.approx(
        report["mlp_ensemble"]["reward_rmse"] / physics["reward_rmse"])
    like = report["ensemble_vs_physics_like_for_like"]
    assert like["at_commanded_state"] == pytest.approx(
        report["ensemble"]["reward_rmse_at_target_state"] / physics["reward_rmse"])
    assert like["at_predicted_state"] == pytest.approx(
        report["ensemble"]["reward_rmse"] / physics["reward_rmse_at_predicted_state"])
    ensemble = report["ensemble"]
    assert len(ensemble["member_reward_rmse"]) == 3 and ensemble["epistemic_reward_std"] > 0
    assert ensemble["reward_rmse_at_target_state"] < 0.05  # the reward head alone at the commanded state
    assert "_predicted_next_obs" not in ensemble
    assert report["physics_residual"] is ensemble  # the key the recorded reports use
    out = CliRunner().invoke(app, ["bench", "model", "--data", str(path), "--max-epochs", "10",
                                   "--json", str(tmp_path / "r.json")])
    assert out.exit_code == 0, out.output
    assert "physics" in out.output and "mlp_ensemble" in out.output
