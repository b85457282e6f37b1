"""The anchored ensemble dynamics model of AE-DYNA (paper §III.B, appendix B; Pearce et al. 2018).

M small tanh MLPs predict the state change and the reward. Every member is initialised
at, and regularised towards, its own anchor theta_anc ~ N(0, Sigma_prior), drawn once and
kept fixed, so that the ensemble's spread approximates the posterior: members agree
where there is data and fall back to their (different) priors where there is none.

    L_j = 1/N ||y - f_j(x)||^2 + 1/N ||Gamma^1/2 (theta_j - theta_anc,j)||^2,
    Gamma_ii = sigma_eps^2 / sigma_prior_i^2

The members are trained together: each layer is one stacked (M, in, out) tensor and a
forward pass is one `torch.baddbmm` per layer. Inputs are normalised to [-1, 1], targets
standardised; `sigma_eps` is given in standardised target units. Early stopping on a
20 % validation split (its own split per member) plus a loss threshold bound the fit.

Reward model (`reward_input`): "joint" is one network (s, a) -> (ds, r) per member;
"next_state" adds a reward network on the (predicted) next state, r = g_j(s + ds_j),
because at FERMI the reward depends only on where the machine lands.

Reward model (`model`): "ensemble" is the above; "physics-residual" (the default) makes each member's reward
net a super-Gaussian ridge with pedestal, r = p + amp exp(-(|L^T(s' - c)|^2 / 2)^beta), plus a
small anchored network residual. At every fit the ridge is refitted to the data passed in
(SciPy least squares, machine_interface.fermi_twin.fit_landscape) and each member's ridge
parameters are anchored at that fit plus its own fixed draw of `ridge_prior_scale` standard
errors: a 17-parameter ridge extrapolates to the peak where ~750 points leave a network
guessing (benchmarks/decisions/017-physics-residual-model.md).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator
from scipy.optimize import nnls
from torch import nn

from agents.base import FLOAT_BYTES, MemoryPart, mlp_parameters
from machine_interface.fermi_twin import fit_landscape, ridge_intensity, ridge_size

FloatArray = NDArray[np.float64]


class EnsembleConfig(BaseModel):
    """The dynamics model of AE-DYNA-SAC and ME-TRPO. The networks have the paper's sizes: 3 members, two tanh
    layers of 15-25 units, patience ~20, 20 % validation.

    The reward model is the physics-residual ensemble with the ridge's centre kept in the box
    (benchmarks/decisions/018-ridge-centre-in-box-default.md): on the twin AE-DYNA-SAC solved 3 of 10 seeds within
    300 real steps against 1 of 10 with the paper's MLP ensemble (`model="ensemble"`); on the noise-free simulator
    AE-DYNA-SAC's median fell from 150 to 100 steps and ME-TRPO's from 150 to 100 (twin: 450 both). The MLP
    ensemble stays for envs with no ridge (the pendulum) and for tests that are not about the model.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    n_members: int = Field(3, ge=1, le=32, description="ensemble size M")
    hidden_units: int = Field(20, ge=2, le=512)
    hidden_layers: int = Field(2, ge=1, le=4)
    reward_input: Literal["next_state", "joint"] = Field(
        "next_state", description="reward network on the predicted next state, or one joint (s,a)->(ds,r) net"
    )
    sigma_eps: float = Field(0.05, gt=0, le=2, description="aleatoric noise std, standardised target units")
    prior_std: float = Field(1.0, gt=0, le=10, description="prior std: weights ~ N(0, prior_std^2/fan_in)")
    learning_rate: float = Field(3e-3, gt=0, le=0.1, description="paper: 1e-3..1e-4; 3e-3 fits faster")
    batch_size: int = Field(32, ge=1, le=4096)
    max_epochs: int = Field(300, ge=1, le=100_000)
    patience: int = Field(20, ge=1, le=10_000, description="epochs without validation gain before a member stops")
    validation_fraction: float = Field(0.2, gt=0, lt=1)
    loss_threshold: float = Field(
        0.0, ge=0, le=1e6, description="a member also stops once its validation MSE is below this"
    )
    model: Literal["ensemble", "physics-residual"] = Field(
        "physics-residual",
        description="reward net: the MLP ensemble, or a refitted ridge per member plus a small residual net",
    )
    residual_units: int = Field(8, ge=0, le=512, description="physics-residual: residual net width (0: ridge only)")
    residual_prior_std: float = Field(0.1, gt=0, le=10, description="physics-residual: the residual net's prior std")
    ridge_prior_scale: float = Field(
        3.0, gt=0, le=100, description="physics-residual: anchor spread of the ridge parameters, in standard errors"
    )
    ridge_restarts: int = Field(5, ge=5, le=100, description="physics-residual: seeded starts of the ridge fit")
    recency_half_life: int = Field(
        0, ge=0, le=10_000_000, description="rows in time order: the newest weighs 1, a half-life older 1/2 (0: "
        "every row alike); on a drifting machine the recent data is what is still true"
    )
    heteroscedastic: bool = Field(
        True, description="physics-residual: noise variance a + b * (r - p), fitted to the ridge's residuals, "
        "weights the fit and sets each prediction's interval"
    )
    ridge_center_in_box: bool = Field(
        True, description="physics-residual: keep the ridge's centre inside the observation box in the fit "
        "(an early fit, before the data reaches the peak, can put it far outside: "
        "benchmarks/decisions/018-ridge-centre-in-box-default.md)"
    )
    ridge_members: Literal["anchored", "bootstrap"] = Field(
        "anchored", description="physics-residual: each member's ridge anchored at the one fit plus its draw of "
        "standard errors, or at its own fit to a bootstrap resample (members then disagree where the data "
        "does not identify the peak, which local standard errors of one fit do not show)"
    )

    @model_validator(mode="after")
    def _ridge_on_next_state(self) -> EnsembleConfig:
        if self.model == "physics-residual" and self.reward_input != "next_state":
            raise ValueError("model 'physics-residual' is a reward model of the next state: reward_input 'next_state'")
        return self

    def held_out(self, n: int) -> int:
        """Rows of `n` the fraction asks to hold out for early stopping: at least one (below 5 rows, none)."""
        return max(1, round(self.validation_fraction * n)) if n >= 5 else 0

    def validation_rows(self, n: int) -> int:
        """Rows of `n` held out: `held_out`, but always one fewer than `n`, so that a fit on fewer rows than
        its config was checked for (agents.ae_dyna: `initial_steps`) still has a row to train on."""
        return min(self.held_out(n), max(n - 1, 0))

    def memory_estimate(self, obs_dim: int, act_dim: int, validation_batch: int, prefix: str = "ensemble."
                        ) -> list[MemoryPart]:
        """What the ensemble allocates, in float32 bytes, apart from the data it is fitted on (that grows with a
        run's budget, not with the config): the networks (weights, anchors, gradient, Adam's two moments and the
        best weights kept for early stopping: 6 copies), one fit minibatch's activations (forward and gradient)
        and one batched prediction of `validation_batch` states by every member (two layers alive at a time)."""
        m, h, layers = self.n_members, self.hidden_units, self.hidden_layers
        joint = self.reward_input == "joint"
        params = mlp_parameters([obs_dim + act_dim, *([h] * layers), obs_dim + (1 if joint else 0)])
        if self.model == "physics-residual":
            params += mlp_parameters([obs_dim, *([self.residual_units] * layers), 1]) if self.residual_units else 0
        elif not joint:
            params += mlp_parameters([obs_dim, *([h] * layers), 1])
        width = max(h, self.residual_units, obs_dim + act_dim)
        return [
            MemoryPart("the model's networks", (prefix + "n_members", prefix + "hidden_units"),
                       f"6 copies of n_members * {params:,} parameters * 4 B", 6 * m * params * FLOAT_BYTES),
            MemoryPart("a model fit's minibatch", (prefix + "batch_size", prefix + "n_members"),
                       "n_members * batch_size * hidden_units * hidden_layers * 2 * 4 B",
                       2 * m * self.batch_size * h * layers * FLOAT_BYTES),
            MemoryPart("a batched prediction by every member", (prefix + "n_members",),
                       f"n_members * {validation_batch:,} states * 2 * {width} units * 4 B",
                       2 * m * validation_batch * width * FLOAT_BYTES),
        ]


class BatchedMLP(nn.Module):
    """M independent tanh MLPs as stacked tensors: x (M, B, in) -> (M, B, out).

    `anchors` (a buffer, never trained) hold each member's draw from the prior; `gamma`
    holds 1/sigma_prior^2 per parameter tensor, so the anchor penalty is sigma_eps^2 * sum
    gamma * (theta - anchor)^2.
    """

    def __init__(self, n_members: int, n_in: int, n_out: int, hidden: int, layers: int, prior_std: float,
                 generator: torch.Generator) -> None:
        super().__init__()
        sizes = [n_in, *([hidden] * layers), n_out]
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        self.prior_stds: list[tuple[float, float]] = []
        for fan_in, fan_out in itertools.pairwise(sizes):
            w_std = prior_std / math.sqrt(fan_in)  # "the weights of the last layer normalised by its number of nodes"
            b_std = prior_std if fan_out != n_out else prior_std / math.sqrt(fan_in)
            w = torch.randn(n_members, fan_in, fan_out, generator=generator) * w_std
            b = torch.randn(n_members, 1, fan_out, generator=generator) * b_std
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))
            self.prior_stds.append((w_std, b_std))
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            self.register_buffer(f"anchor_w{i}", w.detach().clone())
            self.register_buffer(f"anchor_b{i}", b.detach().clone())
        self.n_members = n_members

    def anchors(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        return [(getattr(self, f"anchor_w{i}"), getattr(self, f"anchor_b{i}")) for i in range(len(self.weights))]

    def reset_to_anchors(self) -> None:
        """Start a fit at the anchors (the paper's initialisation from the prior draw)."""
        with torch.no_grad():
            for (w, b), (aw, ab) in zip(zip(self.weights, self.biases, strict=True), self.anchors(), strict=True):
                w.copy_(aw)
                b.copy_(ab)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.tanh(x)
        return x

    def anchor_penalty(self) -> torch.Tensor:
        """Per member: sum_i (theta_i - anchor_i)^2 / sigma_prior_i^2 (times sigma_eps^2 gives Gamma)."""
        total = torch.zeros(self.n_members)
        for (w, b), (aw, ab), (w_std, b_std) in zip(
            zip(self.weights, self.biases, strict=True), self.anchors(), self.prior_stds, strict=True
        ):
            total = total + ((w - aw) ** 2).sum(dim=(1, 2)) / w_std**2 + ((b - ab) ** 2).sum(dim=(1, 2)) / b_std**2
        return total


class Anchored(Protocol):
    """What `_fit_batched` trains: M members at once, each pulled toward its own anchor."""

    n_members: int

    def __call__(self, x: torch.Tensor) -> torch.Tensor: ...
    def parameters(self) -> Iterator[nn.Parameter]: ...
    def anchor_penalty(self) -> torch.Tensor: ...
    def reset_to_anchors(self) -> None: ...


def torch_ridge(s: torch.Tensor, theta: torch.Tensor) -> torch.Tensor:
    """fermi_twin.ridge_intensity with a pedestal, batched over members: s (M, B, n), theta (M, P) -> (M, B)."""
    n = s.shape[-1]
    amp, beta = theta[:, 0:1], torch.exp(theta[:, 1:2])
    center = theta[:, 2 : 2 + n]
    rows, cols = torch.tril_indices(n, n)
    lower = torch.zeros(theta.shape[0], n, n, dtype=theta.dtype)
    lower[:, rows, cols] = theta[:, 2 + n : 2 + n + len(rows)]
    diag = torch.arange(n)
    lower[:, diag, diag] = torch.exp(lower[:, diag, diag])
    z = torch.bmm(s - center[:, None, :], lower)  # rows (L^T (s - c))^T
    q = (z**2).sum(dim=-1).clamp_min(1e-12)
    return theta[:, -1:] + amp * torch.exp(-((q / 2.0) ** beta))


class RidgeResidual(nn.Module):
    """Per member: the ridge (its own anchored parameters) plus a small anchored MLP, on the
    scaled next state x in [-1, 1]; outputs the standardised reward (M, B, 1) like BatchedMLP.

    `set_prior` (at each fit) moves the anchors to the new ridge fit plus each member's fixed
    draw `z` of standard errors, and the scalers; the penalty is sum ((theta - anchor) / prior std)^2.
    """

    z: torch.Tensor
    anchor_theta: torch.Tensor
    start_theta: torch.Tensor
    theta_std: torch.Tensor
    low: torch.Tensor
    span: torch.Tensor
    y_stats: torch.Tensor
    noise: torch.Tensor

    def __init__(self, n_members: int, n_in: int, config: EnsembleConfig, generator: torch.Generator) -> None:
        super().__init__()
        size = ridge_size(n_in, True)
        self.n_members = n_members
        self.theta = nn.Parameter(torch.zeros(n_members, size, dtype=torch.float64))
        self.register_buffer("z", torch.randn(n_members, size, generator=generator, dtype=torch.float64))
        self.register_buffer("anchor_theta", torch.zeros(n_members, size, dtype=torch.float64))
        self.register_buffer("start_theta", torch.zeros(n_members, size, dtype=torch.float64))
        self.register_buffer("theta_std", torch.ones(size, dtype=torch.float64))
        self.register_buffer("low", torch.zeros(n_in, dtype=torch.float64))
        self.register_buffer("span", torch.ones(n_in, dtype=torch.float64))
        self.register_buffer("y_stats", torch.tensor([0.0, 1.0], dtype=torch.float64))  # reward mean, std
        self.register_buffer("noise", torch.zeros(2, dtype=torch.float64))  # variance a + b * (r - p)
        self.residual = (BatchedMLP(n_members, n_in, 1, config.residual_units, config.hidden_layers,
                                    config.residual_prior_std, generator) if config.residual_units else None)
        self.prior_scale = config.ridge_prior_scale

    def set_prior(self, theta: FloatArray, std: FloatArray, low: FloatArray, span: FloatArray, y_mean: float,
                  y_std: float, noise: FloatArray, member_thetas: FloatArray | None = None) -> None:
        """`member_thetas` (M, size): each member's own fit (bootstrap), its anchor and start; without
        them every member starts at `theta` and is anchored at theta + z * prior std."""
        with torch.no_grad():
            prior_std = torch.as_tensor(self.prior_scale * std)
            self.theta_std.copy_(prior_std)
            if member_thetas is None:
                self.anchor_theta.copy_(torch.as_tensor(theta)[None] + self.z * prior_std)
                self.start_theta.copy_(torch.as_tensor(theta).expand_as(self.start_theta))
            else:
                self.anchor_theta.copy_(torch.as_tensor(member_thetas))
                self.start_theta.copy_(torch.as_tensor(member_thetas))
            self.low.copy_(torch.as_tensor(low))
            self.span.copy_(torch.as_tensor(span))
            self.y_stats.copy_(torch.tensor([y_mean, y_std]))
            self.noise.copy_(torch.as_tensor(noise))

    def _load_from_state_dict(self, state_dict: dict[str, Any], prefix: str, *args: Any, **kwargs: Any) -> None:
        start = state_dict.get(prefix + "start_theta")
        if start is not None and start.dim() == 1:  # a stored model whose members share one start
            state_dict[prefix + "start_theta"] = start.expand(self.n_members, -1).clone()
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    def reset_to_anchors(self) -> None:
        """Ridges start at the prior fit (bootstrap: their own fit), not at their anchors: started one
        draw away, gradient descent on the non-convex ridge sometimes ends in another basin (a member
        at RMSE 0.5)."""
        with torch.no_grad():
            self.theta.copy_(self.start_theta)
        if self.residual is not None:
            self.residual.reset_to_anchors()

    def ridge(self, x: torch.Tensor) -> torch.Tensor:
        """The members' ridges in reward units, (M, B)."""
        s = self.low + (x.double() + 1.0) / 2.0 * self.span
        return torch_ridge(s, self.theta)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = ((self.ridge(x) - self.y_stats[0]) / self.y_stats[1])[..., None].float()
        return out if self.residual is None else out + self.residual(x)

    def anchor_penalty(self) -> torch.Tensor:
        total = (((self.theta - self.anchor_theta) / self.theta_std) ** 2).sum(dim=1).float()
        return total if self.residual is None else total + self.residual.anchor_penalty()

    def noise_std(self, reward: FloatArray) -> FloatArray:
        """The aleatoric std (reward units) where the ridge predicts `reward`: sqrt(a + b (r - p))."""
        pedestal = float(self.anchor_theta[:, -1].mean())
        a, b = (float(v) for v in self.noise)
        return np.sqrt(np.maximum(a + b * np.maximum(np.asarray(reward) - pedestal, 0.0), 1e-12))


def fit_ridge_prior(states: FloatArray, rewards: FloatArray, seed: int, restarts: int,
                    heteroscedastic: bool, center_bounds: tuple[FloatArray, FloatArray] | None = None,
                    ) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The ridge with pedestal fitted to (s', r): theta, its standard errors and the noise model (a, b).

    Heteroscedastic: the noise variance a + b * (ridge - p) (relative noise near the top, the
    pedestal's far from it) is fitted to the squared residuals (NNLS) and the ridge refitted with
    weights 1 / variance, twice; otherwise b = 0. Standard errors from the (weighted) Jacobian.
    """
    theta, _ = fit_landscape(states, rewards, seed, pedestal=True, restarts=restarts, center_bounds=center_bounds)
    weights = np.ones(len(rewards))
    coef = np.array([float(np.mean((ridge_intensity(states, theta) - rewards) ** 2)), 0.0])
    for _ in range(2 if heteroscedastic else 0):
        pred = ridge_intensity(states, theta)
        features = np.stack([np.ones(len(pred)), np.maximum(pred - theta[-1], 0.0)], axis=1)
        coef, _ = nnls(features, (pred - rewards) ** 2)
        weights = 1.0 / np.maximum(features @ coef, 1e-8)
        theta, _ = fit_landscape(states, rewards, seed, pedestal=True, restarts=restarts, weights=weights,
                                 center_bounds=center_bounds)
    eps = 1e-6
    jac = np.stack([(ridge_intensity(states, theta + eps * e) - ridge_intensity(states, theta - eps * e)) / (2 * eps)
                    for e in np.eye(len(theta))], axis=1)
    if not heteroscedastic:
        weights = weights / coef[0]
    cov = np.linalg.pinv(jac.T @ (weights[:, None] * jac))
    std = np.clip(np.sqrt(np.maximum(np.diag(cov), 0.0)), 1e-4, 0.5)
    return theta, std, coef


def bootstrap_ridges(states: FloatArray, rewards: FloatArray, weights: FloatArray, n_members: int,
                     rng: np.random.Generator, restarts: int,
                     center_bounds: tuple[FloatArray, FloatArray] | None = None) -> FloatArray:
    """One ridge per member, each fitted (with the prior's weights) to its own bootstrap resample of
    the rows: (n_members, size). Where the data pins the peak they agree; where it does not (the data
    has not reached the top), resamples land in different basins and the members say so."""
    fits = []
    for _ in range(n_members):
        rows = rng.integers(0, len(rewards), len(rewards))
        theta, _ = fit_landscape(states[rows], rewards[rows], int(rng.integers(2**31)), pedestal=True,
                                 restarts=restarts, weights=weights[rows], center_bounds=center_bounds)
        fits.append(theta)
    return np.stack(fits)


@dataclass
class FitReport:
    epochs: int  # epochs run (the longest member)
    train_mse: list[float]  # per member, standardised units, at the kept weights
    val_mse: list[float]


class _Scaler:
    """Affine maps: inputs to [-1, 1] (by given bounds), targets to zero mean / unit std."""

    def __init__(self, low: FloatArray, high: FloatArray) -> None:
        self.low = np.asarray(low, dtype=np.float64)
        span = np.asarray(high, dtype=np.float64) - self.low
        self.span = np.where(span > 1e-12, span, 1.0)

    def __call__(self, x: FloatArray) -> FloatArray:
        return 2.0 * (x - self.low) / self.span - 1.0


def recency_weights(n: int, half_life: int) -> FloatArray | None:
    """Row weights (mean 1) halving every `half_life` rows back from the newest; None when off."""
    if half_life <= 0 or n == 0:
        return None
    weights = 0.5 ** ((n - 1 - np.arange(n)) / half_life)
    return np.asarray(weights / weights.mean(), dtype=np.float64)


def _fit_batched(
    net: Anchored, x: FloatArray, y: FloatArray, config: EnsembleConfig, rng: np.random.Generator,
    weights: FloatArray | None = None, tick: Callable[[], None] | None = None,
) -> FitReport:
    """Minibatch Adam on all members at once, each with its own 80/20 split and early stopping;
    `weights` (per row, mean 1: inverse noise variances) weight the squared errors; `tick` is called after
    every epoch (the owner's progress and stop: agents.base.Agent.tick)."""
    m = net.n_members
    n = len(x)
    n_val = config.validation_rows(n)  # a budget below `initial_steps` or paused steps: fewer rows than planned
    n_tr = n - n_val
    perms = np.stack([rng.permutation(n) for _ in range(m)])
    tr_idx = torch.as_tensor(perms[:, :n_tr])
    val_idx = torch.as_tensor(perms[:, n_tr:]) if n_val else tr_idx
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.float32)
    wt = torch.as_tensor(np.ones(n) if weights is None else weights, dtype=torch.float32)[:, None]
    x_val, y_val, w_val = xt[val_idx], yt[val_idx], wt[val_idx]  # (M, n_val, .)
    gamma_scale = config.sigma_eps**2 / max(n_tr, 1)  # (1/N) Gamma with Gamma = sigma_eps^2 / sigma_prior^2
    net.reset_to_anchors()
    opt = torch.optim.Adam(net.parameters(), lr=config.learning_rate)
    best = torch.full((m,), float("inf"))
    best_state = [p.detach().clone() for p in net.parameters()]
    waited = torch.zeros(m, dtype=torch.long)
    active = torch.ones(m, dtype=torch.bool)
    batch = min(config.batch_size, n_tr)
    epoch = 0
    for epoch in range(1, config.max_epochs + 1):  # noqa: B007 (epoch reported below)
        order = torch.as_tensor(np.stack([rng.permutation(n_tr) for _ in range(m)]))
        for start in range(0, n_tr, batch):
            cols = order[:, start : start + batch]
            idx = torch.gather(tr_idx, 1, cols)
            pred = net(xt[idx])
            mse = (wt[idx] * (pred - yt[idx]) ** 2).mean(dim=(1, 2))
            loss = (mse + gamma_scale * net.anchor_penalty()).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            val = (w_val * (net(x_val) - y_val) ** 2).mean(dim=(1, 2))
            improved = (val < best) & active
            best = torch.where(improved, val, best)
            for p, saved in zip(net.parameters(), best_state, strict=True):
                saved[improved] = p.detach()[improved]
            waited = torch.where(improved, torch.zeros_like(waited), waited + 1)
            active &= (waited < config.patience) & (best > config.loss_threshold)
        if not bool(active.any()):
            break
        if tick is not None:
            tick()
    with torch.no_grad():
        for p, saved in zip(net.parameters(), best_state, strict=True):
            p.copy_(saved)
        train = (wt[tr_idx] * (net(xt[tr_idx]) - yt[tr_idx]) ** 2).mean(dim=(1, 2))
    return FitReport(epoch, train.tolist(), best.tolist())


@dataclass
class Prediction:
    """Per-member predictions; `mean`/`std` are over members (the epistemic spread)."""

    next_obs: FloatArray  # (M, B, obs_dim)
    rewards: FloatArray  # (M, B)
    reward_noise: FloatArray | None = None  # (B,) aleatoric std where the model knows it per point

    @property
    def next_obs_mean(self) -> FloatArray:
        return self.next_obs.mean(axis=0)

    @property
    def next_obs_std(self) -> FloatArray:
        return self.next_obs.std(axis=0)

    @property
    def reward_mean(self) -> FloatArray:
        return self.rewards.mean(axis=0)

    @property
    def reward_std(self) -> FloatArray:
        return self.rewards.std(axis=0)


class AnchoredEnsemble:
    """(s, a) -> (s', r) for every member; fit on arrays of transitions, predict in batches."""

    def __init__(
        self,
        obs_dim: int,
        action_dim: int,
        config: EnsembleConfig | None = None,
        seed: int | None = None,
        obs_bounds: tuple[FloatArray, FloatArray] | None = None,
        action_bounds: tuple[FloatArray, FloatArray] | None = None,
    ) -> None:
        self.config = config or EnsembleConfig()
        self.obs_dim = obs_dim
        self.action_dim = action_dim
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        gen = torch.Generator().manual_seed(int(self.rng.integers(2**31)))
        c = self.config
        joint = c.reward_input == "joint"
        self.dynamics = BatchedMLP(c.n_members, obs_dim + action_dim, obs_dim + (1 if joint else 0),
                                   c.hidden_units, c.hidden_layers, c.prior_std, gen)
        self.reward_net: BatchedMLP | RidgeResidual | None = None
        if c.model == "physics-residual":
            self.reward_net = RidgeResidual(c.n_members, obs_dim, c, gen)
        elif not joint:
            self.reward_net = BatchedMLP(c.n_members, obs_dim, 1, c.hidden_units, c.hidden_layers, c.prior_std, gen)
        self.obs_bounds = obs_bounds
        self.action_bounds = action_bounds
        # Standardisation of targets; set by fit().
        self.y_mean = np.zeros(obs_dim + 1)
        self.y_std = np.ones(obs_dim + 1)
        self.fitted = False
        self.last_fit: dict[str, FitReport] = {}

    # -- scaling -----------------------------------------------------------------------------
    def _bounds(self, obs: FloatArray, actions: FloatArray) -> None:
        if self.obs_bounds is None:
            self.obs_bounds = (obs.min(axis=0), obs.max(axis=0))
        if self.action_bounds is None:
            self.action_bounds = (actions.min(axis=0), actions.max(axis=0))

    def _inputs(self, obs: FloatArray, actions: FloatArray) -> FloatArray:
        assert self.obs_bounds is not None and self.action_bounds is not None
        return np.concatenate([_Scaler(*self.obs_bounds)(obs), _Scaler(*self.action_bounds)(actions)], axis=-1)

    def _obs_inputs(self, obs: FloatArray) -> FloatArray:
        assert self.obs_bounds is not None
        return _Scaler(*self.obs_bounds)(obs)

    # -- fitting -----------------------------------------------------------------------------
    def fit(
        self, obs: FloatArray, actions: FloatArray, rewards: FloatArray, next_obs: FloatArray,
        tick: Callable[[], None] | None = None,
    ) -> dict[str, FitReport]:
        """Refit every member from its anchor on all the data (targets: ds = s' - s and r); `tick` after each
        epoch of each fit (see `_fit_batched`)."""
        obs, actions, next_obs = (np.asarray(a, dtype=np.float64) for a in (obs, actions, next_obs))
        rewards = np.asarray(rewards, dtype=np.float64).reshape(-1, 1)
        if len(obs) < 2:
            raise ValueError("the dynamics model needs at least 2 transitions")
        self._bounds(np.concatenate([obs, next_obs]), actions)
        targets = np.concatenate([next_obs - obs, rewards], axis=1)
        self.y_mean = targets.mean(axis=0)
        self.y_std = np.maximum(targets.std(axis=0), 1e-6)
        y = (targets - self.y_mean) / self.y_std
        x = self._inputs(obs, actions)
        reports = {}
        recent = recency_weights(len(obs), self.config.recency_half_life)
        if self.reward_net is None:
            reports["joint"] = _fit_batched(self.dynamics, x, y, self.config, self.rng, recent, tick)
        else:
            reports["dynamics"] = _fit_batched(self.dynamics, x, y[:, :-1], self.config, self.rng, recent, tick)
            weights = recent
            if isinstance(self.reward_net, RidgeResidual):
                weights = self._set_ridge_prior(self.reward_net, next_obs, rewards[:, 0])
                if recent is not None:
                    weights = weights * recent / float(np.mean(weights * recent))
            reports["reward"] = _fit_batched(self.reward_net, self._obs_inputs(next_obs), y[:, -1:], self.config,
                                             self.rng, weights, tick)
        self.fitted = True
        self.last_fit = reports
        return reports

    def _set_ridge_prior(self, net: RidgeResidual, next_obs: FloatArray, rewards: FloatArray) -> FloatArray:
        """Refit the ridge prior to this data (never a fixed one: the ridge turns over months);
        returns the rows' weights (inverse noise variance, mean 1)."""
        assert self.obs_bounds is not None
        c = self.config
        low, high = (np.asarray(bound, dtype=np.float64) for bound in self.obs_bounds)
        center_bounds = (low, high) if c.ridge_center_in_box else None
        theta, std, noise = fit_ridge_prior(next_obs, rewards, int(self.rng.integers(2**31)), c.ridge_restarts,
                                            c.heteroscedastic, center_bounds)
        variance = noise[0] + noise[1] * np.maximum(ridge_intensity(next_obs, theta) - theta[-1], 0.0)
        weights = 1.0 / np.maximum(variance, 1e-8)
        members = (bootstrap_ridges(next_obs, rewards, weights, c.n_members, self.rng, c.ridge_restarts, center_bounds)
                   if c.ridge_members == "bootstrap" else None)
        net.set_prior(theta, std, low, _Scaler(*self.obs_bounds).span, float(self.y_mean[-1]), float(self.y_std[-1]),
                      noise, members)
        return np.asarray(weights / weights.mean(), dtype=np.float64)

    # -- prediction --------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, obs: FloatArray, actions: FloatArray) -> Prediction:
        """Every member's next state and reward for a batch (B, .) of states and actions."""
        obs = np.asarray(obs, dtype=np.float64).reshape(-1, self.obs_dim)
        actions = np.asarray(actions, dtype=np.float64).reshape(-1, self.action_dim)
        m = self.config.n_members
        x = torch.as_tensor(self._inputs(obs, actions), dtype=torch.float32).expand(m, -1, -1)
        out = self.dynamics(x).numpy().astype(np.float64)
        d = self.obs_dim
        delta = out[..., :d] * self.y_std[:d] + self.y_mean[:d]
        next_obs = obs[None] + delta
        if self.obs_bounds is not None:
            next_obs = np.clip(next_obs, self.obs_bounds[0], self.obs_bounds[1])
        if self.reward_net is None:
            rewards = out[..., d] * self.y_std[d] + self.y_mean[d]
        else:
            rewards = self.predict_reward(next_obs)
        noise = self.reward_net.noise_std(rewards.mean(axis=0)) if isinstance(self.reward_net, RidgeResidual) else None
        return Prediction(next_obs, rewards, noise)

    @torch.no_grad()
    def predict_reward(self, next_obs: FloatArray) -> FloatArray:
        """Every member's reward (M, B) at given next states, (B, obs_dim) or one per member (M, B, obs_dim):
        the reward net alone, without the state model's error (`reward_input` "next_state" only)."""
        if self.reward_net is None:
            raise ValueError("a joint reward model predicts the reward from (s, a), not from the next state")
        x = torch.as_tensor(self._obs_inputs(np.asarray(next_obs, dtype=np.float64)), dtype=torch.float32)
        if x.dim() == 2:
            x = x.expand(self.config.n_members, -1, -1)
        d = self.obs_dim
        return np.asarray(self.reward_net(x).numpy()[..., 0], dtype=np.float64) * self.y_std[d] + self.y_mean[d]

    def noise_std(self) -> FloatArray:
        """sigma_eps in data units per target (ds..., r): the aleatoric part of a predictive interval."""
        return self.config.sigma_eps * self.y_std

    # -- persistence -------------------------------------------------------------------------
    def state_dict(self) -> dict[str, object]:
        state: dict[str, object] = {
            "dynamics": self.dynamics.state_dict(),
            "y_mean": torch.as_tensor(self.y_mean),
            "y_std": torch.as_tensor(self.y_std),
            "fitted": self.fitted,
        }
        if self.reward_net is not None:
            state["reward"] = self.reward_net.state_dict()
        if self.obs_bounds is not None:
            state["obs_bounds"] = torch.as_tensor(np.stack(self.obs_bounds))
        if self.action_bounds is not None:
            state["action_bounds"] = torch.as_tensor(np.stack(self.action_bounds))
        return state

    def load_state_dict(self, state: dict[str, object]) -> None:
        self.dynamics.load_state_dict(state["dynamics"])  # type: ignore[arg-type]
        if self.reward_net is not None:
            self.reward_net.load_state_dict(state["reward"])  # type: ignore[arg-type]
        self.y_mean = np.asarray(state["y_mean"], dtype=np.float64)
        self.y_std = np.asarray(state["y_std"], dtype=np.float64)
        self.fitted = bool(state["fitted"])
        if "obs_bounds" in state:
            ob = np.asarray(state["obs_bounds"], dtype=np.float64)
            self.obs_bounds = (ob[0], ob[1])
        if "action_bounds" in state:
            ab = np.asarray(state["action_bounds"], dtype=np.float64)
            self.action_bounds = (ab[0], ab[1])
