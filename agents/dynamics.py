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
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

FloatArray = NDArray[np.float64]


class EnsembleConfig(BaseModel):
    """Paper defaults: 3 members, two tanh layers of 15-25 units, patience ~20, 20 % validation."""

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


def _fit_batched(
    net: BatchedMLP, x: FloatArray, y: FloatArray, config: EnsembleConfig, rng: np.random.Generator
) -> FitReport:
    """Minibatch Adam on all members at once, each with its own 80/20 split and early stopping."""
    m = net.n_members
    n = len(x)
    n_val = max(1, round(config.validation_fraction * n)) if n >= 5 else 0
    n_tr = n - n_val
    perms = np.stack([rng.permutation(n) for _ in range(m)])
    tr_idx = torch.as_tensor(perms[:, :n_tr])
    val_idx = torch.as_tensor(perms[:, n_tr:]) if n_val else tr_idx
    xt = torch.as_tensor(x, dtype=torch.float32)
    yt = torch.as_tensor(y, dtype=torch.float32)
    x_val, y_val = xt[val_idx], yt[val_idx]  # (M, n_val, .)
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
            mse = ((pred - yt[idx]) ** 2).mean(dim=(1, 2))
            loss = (mse + gamma_scale * net.anchor_penalty()).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
        with torch.no_grad():
            val = ((net(x_val) - y_val) ** 2).mean(dim=(1, 2))
            improved = (val < best) & active
            best = torch.where(improved, val, best)
            for p, saved in zip(net.parameters(), best_state, strict=True):
                saved[improved] = p.detach()[improved]
            waited = torch.where(improved, torch.zeros_like(waited), waited + 1)
            active &= (waited < config.patience) & (best > config.loss_threshold)
        if not bool(active.any()):
            break
    with torch.no_grad():
        for p, saved in zip(net.parameters(), best_state, strict=True):
            p.copy_(saved)
        train = ((net(xt[tr_idx]) - yt[tr_idx]) ** 2).mean(dim=(1, 2))
    return FitReport(epoch, train.tolist(), best.tolist())


@dataclass
class Prediction:
    """Per-member predictions; `mean`/`std` are over members (the epistemic spread)."""

    next_obs: FloatArray  # (M, B, obs_dim)
    rewards: FloatArray  # (M, B)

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
        self.reward_net = None if joint else BatchedMLP(c.n_members, obs_dim, 1, c.hidden_units, c.hidden_layers,
                                                        c.prior_std, gen)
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
        self, obs: FloatArray, actions: FloatArray, rewards: FloatArray, next_obs: FloatArray
    ) -> dict[str, FitReport]:
        """Refit every member from its anchor on all the data (targets: ds = s' - s and r)."""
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
        if self.reward_net is None:
            reports["joint"] = _fit_batched(self.dynamics, x, y, self.config, self.rng)
        else:
            reports["dynamics"] = _fit_batched(self.dynamics, x, y[:, :-1], self.config, self.rng)
            reports["reward"] = _fit_batched(self.reward_net, self._obs_inputs(next_obs), y[:, -1:], self.config,
                                             self.rng)
        self.fitted = True
        self.last_fit = reports
        return reports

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
            r_std = out[..., d]
        else:
            xr = torch.as_tensor(self._obs_inputs(next_obs), dtype=torch.float32)
            r_std = self.reward_net(xr).numpy()[..., 0].astype(np.float64)
        rewards = r_std * self.y_std[d] + self.y_mean[d]
        return Prediction(next_obs, rewards)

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
