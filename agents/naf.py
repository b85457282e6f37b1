"""NAF and NAF2: Q-learning with a quadratic advantage, so that max_a Q(s, a) = V(s) is analytic.

Q(s, a) = V(s) - 1/2 (a - mu(s))^T P(s) (a - mu(s)),  P = L L^T,  L lower-triangular with an
exponentiated diagonal (Gu et al. 2016). One network: a shared tanh body and three heads V, mu, L.
- NAF: one network, soft (Polyak) target, TD target y = r + gamma (1 - terminated) V_targ(s').
- NAF2 (Hirlaender & Bruchon, §III.A and appendix A): twin networks, y = r + gamma (1 - terminated)
  min_i V_targ,i(s'), both regressed to y; the policy is mu of network 1; target smoothing: clipped
  Gaussian noise on the replayed actions.
Truncation is not termination: a truncated transition still bootstraps.

Actions are handled in units of the half action range (the net sees and emits [-1, 1]^n); the env
gets them scaled back. Transitions can be added before or between `learn` calls (`add_transitions`),
and `learn_offline(data, budget)` is `budget` gradient steps on them, so a buffer recorded on the
machine (agents.data.Transitions) starts the training; with `track_commands` the recorded commanded
settings are the states.
"""

from __future__ import annotations

import io
import json
import time
from collections.abc import Callable
from typing import Annotated, Any, ClassVar, Literal, Self, cast

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator
from torch import nn

from agents.aim import AimAbove, FinalApproachConfig, aimed_actions
from agents.base import (
    FLOAT_BYTES,
    MAX_BUFFER,
    MAX_LAYERS,
    MAX_STEPS,
    Agent,
    Callback,
    CommandTracker,
    CommandTrackingConfig,
    LayerWidth,
    MemoryPart,
    Progress,
    RemovedOption,
    TrackCommands,
    actuators_of,
    check_memory,
    mlp_parameters,
    without_removed_options,
)
from agents.data import Transitions
from machine_interface.fermi_twin import fit_landscape, ridge_intensity, ridge_size

CHECKPOINT_FORMAT = 1
# The final approach's ridge is fitted to the newest rows only: the fit costs ~1 s per 1000 rows (2 cores),
# and a long-lived buffer holds an older machine than the one being corrected.
AIM_FIT_ROWS = 2000

# Options whose experiments were measured and rejected (the figures stay on the decision pages): a stored policy or
# run's params may carry one at the value the code keeps, anything else is refused (agents.base.RemovedOption).
NAF_REMOVED_OPTIONS: dict[str, RemovedOption] = {
    "n_step": RemovedOption(1, "benchmarks/decisions/003-naf2-second-tuning-round.md"),
    "mu_head": RemovedOption("tanh", "benchmarks/decisions/002-naf2-first-tuning-round.md"),
    "bootstrap_terminal": RemovedOption(False, "benchmarks/decisions/016-naf2-on-twin-before-the-anchor.md"),
}
NAF2_REMOVED_OPTIONS: dict[str, RemovedOption] = {
    **NAF_REMOVED_OPTIONS,
    "twin_target": RemovedOption("min", "benchmarks/decisions/025-naf2-three-changes-rejected-and-failure-counts.md"),
}

RewardFromEstimate = Annotated[bool, Field(
    description="learn from the confirmation's estimate of the intensity where the env confirmed a reading "
    "(reward - intensity + estimate), instead of the single reading that triggered it")]


class NAFBaseConfig(CommandTrackingConfig, FinalApproachConfig):
    """What NAF and NAF2 share; every value can be overridden (CLI `--param KEY=VALUE`, API params).

    The paper gives the algorithm, not these numbers; the defaults are the values tuned on the
    simulated FERMI (each measurement: benchmarks/decisions/002-naf2-first-tuning-round.md and
    benchmarks/decisions/003-naf2-second-tuning-round.md).
    Measured on 2 seeds x 800 steps unless noted (median steps to a 100 % verification):
    - observations mapped to [-1, 1] (built in): never solved -> ~60 % success at 600 steps;
    - gamma 0.9 (10-step episodes): 0.99 made V ~ -13 and still falling at 600 steps, never solved;
      0.8 and 0.95 were worse than 0.9 (one seed of two unsolved each);
    - mu = 1.5 tanh(.), clipped to the box when acting: tanh with scale 1 under-steps (the best action
      far from the optimum is on the box edge); scale 1.5 solved in 525, 2.0 in 675; an unbounded
      linear mu did not solve in 800 (it converged to a fixed point short of the threshold);
    - reward_power 0.5 (learn from -sqrt(1 - I)): -(1 - I) barely differs just under the 0.95 threshold,
      where a policy learning from it settles at I ~ 0.9; the square root sharpens the differences there:
      525 -> 425 steps; 0.3 gave shorter episodes but solved later; log(I) was much worse;
    - exploration sigma 0.5 of the half action range (0.3 and 0.7 constant were worse), starting at 0.8
      and falling linearly to 0.5 over the first 500 steps;
    - learning rate 3e-3 was worse than 1e-3; polyak 0.99 was much worse than 0.995 (nothing solved).
    With these values NAF2 (noise-free, 5 seeds, budget 1500, 1 thread) solved in a median 550 steps (550, 500,
    900, 550, 400), final success 1.00 (min 0.90), final length 4.57 (targets 600 and 4.6):
    benchmarks/results/archive/sample_efficiency_naf2_final_1thread.json. That run learnt from read-backs and
    single readings with the policy alone; NAF2's defaults add the tracked commands, the confirmation's estimate
    and the final approach (NAF2Config), and its figures are benchmarks/README.md's rows S6-S7.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    hidden_sizes: list[LayerWidth] = Field(default_factory=lambda: [100, 100], min_length=1, max_length=MAX_LAYERS,
                                           description="tanh body")
    learning_rate: float = Field(1e-3, gt=0, le=1)
    polyak: float = Field(0.995, ge=0, lt=1, description="target <- polyak * target + (1 - polyak) * online")
    gamma: float = Field(0.9, ge=0, le=1, description="discount")
    batch_size: int = Field(100, ge=1, le=65_536)
    gradient_steps: int = Field(10, ge=1, le=1000, description="gradient steps per real environment step")
    warmup_steps: int = Field(50, ge=0, le=MAX_STEPS,
                              description="real steps with uniformly random actions before learning")
    buffer_size: int = Field(100_000, ge=1, le=MAX_BUFFER)
    # Recent-biased replay: half of each minibatch from the last 200 transitions (the rest uniform).
    # With the exploration above, 5 seeds x 800 steps: 550, 500, -, 550, 400 steps and episodes of 4.57
    # (uniform replay: 500, 350, 500, -, 450 and 4.64): the fresh data sharpens the policy where it acts now.
    recent_fraction: float = Field(
        0.5, ge=0, le=1, description="share of each minibatch drawn from the last `recent_window` transitions"
    )
    recent_window: int = Field(200, ge=1, le=MAX_BUFFER, description="size of the recent window for `recent_fraction`")
    reward_scale: float = Field(1.0, gt=0, le=1e6, description="rewards are multiplied by this before learning")
    reward_power: float = Field(
        0.5, gt=0, le=1, description="learn from sign(r) |r|^p: p < 1 sharpens the differences near r = 0"
    )
    # Exploration, in units of the half action range. Larger early: 0.8 falling linearly to 0.5 over
    # the first 500 real steps (then constant 0.5) took the 5-seed median from 650 to 500 steps at
    # budget 800 (seeds 0-4: 500, 350, 500, -, 450; constant 0.5: 450, 400, 650, 700, 800); starting at
    # 1.0 (650) or decaying over 800 steps (450, but episodes of 5.4) was worse
    # (benchmarks/decisions/003-naf2-second-tuning-round.md).
    noise_sigma: float = Field(0.8, ge=0, le=100, description="Gaussian exploration noise (initial for decays)")
    noise_final: float = Field(0.5, ge=0, le=100, description="noise at the end of a decay")
    noise_schedule: Literal["constant", "linear", "episode"] = Field(
        "linear", description="constant; linear from noise_sigma to noise_final over noise_decay_steps; "
        "episode: noise_sigma / (episode + 1), floored at noise_final"
    )
    noise_decay_steps: int = Field(500, ge=1, le=MAX_STEPS)
    # mu = mu_scale tanh(.), in units of the half action range; the action is clipped to the box when acting.
    mu_scale: float = Field(1.5, gt=0, le=100, description="mu = mu_scale * tanh(.)")
    log_diag_clamp: float = Field(5.0, gt=0, le=50, description="bound on log of L's diagonal, for stability")
    grad_clip: float | None = Field(None, gt=0, le=1e6, description="max gradient norm; None: no clipping")
    # A reading above the threshold is followed by the success rule's confirmation readings at the same
    # setting (the env's info["estimate"]: the mean of their fresh shots, the triggering reading left out,
    # so not biased by having been selected). Near the top, where one reading's noise (~8 % on the twin)
    # is as wide as the success band, that estimate ranks settings far better than the single reading.
    # Measured on NAF2 (benchmarks/decisions/024-naf2-reward-from-estimate.md): on the twin, seeds 0-9 at
    # 1000 real steps, 5 of 10 solved against 2 (measured final success 0.94 against 0.89, length 4.79 against 5.29;
    # seed 2 falls from 0.99 to 0.17 true), held-out seeds 10-14 2 of 5 against 1 (true median 1.00 against 0.80);
    # noise 0.03 + lag 0.3 5 of 5 solved, median 950, against 4 of 5, 900. It needs commanded settings to learn
    # from: with read-backs it was not robust on the twin (benchmarks/decisions/016-naf2-on-twin-before-the-anchor.md,
    # seed 10: 0.05 against 0.84 true). Readings that are exact (the noise-free simulator) are their own estimate.
    reward_from_estimate: RewardFromEstimate = True
    # The final approach (`aim_above`, agents.aim) rates settings with a ridge with pedestal fitted to the replay
    # buffer's (setting, intensity) rows; it needs the env's reward -(1 - I). Training is unchanged: exploration
    # acts on mu.

    removed_options: ClassVar[dict[str, RemovedOption]] = NAF_REMOVED_OPTIONS
    network_members: ClassVar[int] = 1  # NAF2: the twins

    @model_validator(mode="before")
    @classmethod
    def _drop_removed_options(cls, data: Any) -> Any:
        return without_removed_options(cls.__name__, data, cls.removed_options)

    @model_validator(mode="after")
    def _fits_in_memory(self, info: ValidationInfo) -> Self:
        """Refused here, before a run is created, rather than when the worker allocates it. NAF samples its
        minibatches with replacement and clips its recent window to the buffer, so no other combination of
        fields breaks it."""
        check_memory(self, self.memory_estimate(actuators_of(info)))
        return self

    def memory_estimate(self, actuators: int) -> list[MemoryPart]:
        """What NAF allocates, in float32 bytes, for observation = action width `actuators` (FERMI's convention):
        the replay buffer (obs, action, reward, next obs, terminated per row), the networks (online, target,
        gradient and Adam's two moments: 5 copies of every member) and one update's activations (the online
        forward kept for the backward pass, its gradients and the target's forward: 3 per unit and row)."""
        n, m = actuators, self.network_members
        head = 1 + n + n * (n + 1) // 2  # V | mu | entries of L
        params = mlp_parameters([n, *self.hidden_sizes, head])
        units = sum(self.hidden_sizes) + head
        return [
            MemoryPart("the replay buffer", ("buffer_size",), "buffer_size * (2 obs + act + 2) * 4 B",
                       self.buffer_size * (3 * n + 2) * FLOAT_BYTES),
            MemoryPart("the networks", ("hidden_sizes",),
                       f"5 copies of {m} network(s) of {params:,} parameters * 4 B", 5 * m * params * FLOAT_BYTES),
            MemoryPart("one update's activations", ("batch_size", "hidden_sizes"),
                       f"batch_size * {m} * {units:,} units * 3 * 4 B", 3 * self.batch_size * m * units * FLOAT_BYTES),
        ]

    def noise_at(self, steps: int, episodes: int) -> float:
        if self.noise_schedule == "constant":
            return self.noise_sigma
        if self.noise_schedule == "linear":
            frac = min(1.0, steps / self.noise_decay_steps)
            return self.noise_sigma + frac * (self.noise_final - self.noise_sigma)
        return max(self.noise_final, self.noise_sigma / (episodes + 1))


class NAFConfig(NAFBaseConfig):
    """Plain NAF: one network, the baseline of the paper.

    The tracked commands, the confirmation's estimate and the final approach were measured with NAF2 only
    (benchmarks/decisions/023, 024 and 026); plain NAF keeps the settings it was measured with: it learns
    from the read-backs and single readings and acts on mu alone. Under noise 0.03 and lag 0.3 use
    track_commands=True, reward_power=1.0 (benchmarks/decisions/004-naf2-noise-and-lag-issue3.md).
    """

    track_commands: TrackCommands = False
    reward_from_estimate: RewardFromEstimate = False
    aim_above: AimAbove = None


class NAF2Config(NAFBaseConfig):
    """NAF2 adds the twin network (always on) and target smoothing on the replayed actions.

    Smoothing (TD3's usual 0.2 / 0.5 of the action range) was not tuned: exploration, mu and the
    reward transform mattered far more in every measurement.
    """

    smoothing_sigma: float = Field(0.2, ge=0, le=100, description="smoothing noise std, units of the half action range")
    smoothing_clip: float = Field(0.5, ge=0, le=100, description="the smoothing noise is clipped to +-this")
    removed_options: ClassVar[dict[str, RemovedOption]] = NAF2_REMOVED_OPTIONS
    network_members: ClassVar[int] = 2


class EnsembleLinear(nn.Module):
    """`members` independent linear layers evaluated in one batched matmul (the twins of NAF2)."""

    def __init__(self, members: int, in_features: int, out_features: int) -> None:
        super().__init__()
        bound = 1.0 / np.sqrt(in_features)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(members, in_features, out_features).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, out_features).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.baddbmm(self.bias, x, self.weight)


class NAFNetwork(nn.Module):
    """`members` NAF networks side by side: a shared tanh body each; heads V(s), mu(s), entries of L(s).

    Inputs are (batch, obs) (the same states for every member) or (members, batch, obs);
    outputs carry a leading member axis. Member 0 is the policy network.
    """

    def __init__(
        self, obs_dim: int, act_dim: int, config: NAFBaseConfig, members: int = 1,
        obs_low: NDArray[Any] | None = None, obs_high: NDArray[Any] | None = None,
    ) -> None:
        super().__init__()
        # Bounded observations are mapped to [-1, 1], where the tanh body is most sensitive.
        low = np.zeros(obs_dim) if obs_low is None else np.asarray(obs_low, dtype=np.float64)
        high = np.ones(obs_dim) if obs_high is None else np.asarray(obs_high, dtype=np.float64)
        bounded = np.isfinite(low) & np.isfinite(high) & (high > low)
        scale = np.where(bounded, 2.0 / np.where(bounded, high - low, 1.0), 1.0)
        shift = np.where(bounded, -1.0 - low * scale, 0.0)
        self.obs_scale: torch.Tensor
        self.obs_shift: torch.Tensor
        self.register_buffer("obs_scale", torch.as_tensor(scale, dtype=torch.float32))
        self.register_buffer("obs_shift", torch.as_tensor(shift, dtype=torch.float32))
        layers: list[nn.Module] = []
        width = obs_dim
        for size in config.hidden_sizes:
            layers += [EnsembleLinear(members, width, size), nn.Tanh()]
            width = size
        self.body = nn.Sequential(*layers)
        self.n_entries = act_dim * (act_dim + 1) // 2
        self.heads = EnsembleLinear(members, width, 1 + act_dim + self.n_entries)  # V | mu | L entries
        self.members = members
        self.act_dim = act_dim
        self.mu_scale = config.mu_scale
        self.log_diag_clamp = config.log_diag_clamp
        self.rows, self.cols = torch.tril_indices(act_dim, act_dim)
        self.diag = (self.rows == self.cols).nonzero().squeeze(-1)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """V (members, batch), mu (members, batch, n), L (members, batch, n, n)."""
        obs = obs * self.obs_scale + self.obs_shift
        if obs.dim() == 2:
            obs = obs.unsqueeze(0).expand(self.members, -1, -1)
        out = self.heads(self.body(obs))
        n = self.act_dim
        v = out[..., 0]
        mu = self.mu_scale * torch.tanh(out[..., 1 : 1 + n])
        entries = out[..., 1 + n :]
        # exponentiate the diagonal entries so that P = L L^T is positive definite
        log_diag = entries[..., self.diag].clamp(-self.log_diag_clamp, self.log_diag_clamp)
        entries = entries.index_copy(-1, self.diag, torch.exp(log_diag))
        l_matrix = entries.new_zeros(*entries.shape[:-1], n, n)
        l_matrix[..., self.rows, self.cols] = entries
        return v, mu, l_matrix

    def q_value(self, obs: torch.Tensor, action: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Q(s, a) and V(s) per member; the advantage -1/2 |L^T (a - mu)|^2 = -1/2 (a-mu)^T P (a-mu)."""
        v, mu, l_matrix = self(obs)
        diff = (action - mu).unsqueeze(-1)
        advantage = -0.5 * (l_matrix.transpose(-2, -1) @ diff).squeeze(-1).pow(2).sum(-1)
        return v + advantage, v

    def p_matrix(self, obs: torch.Tensor) -> torch.Tensor:
        _, _, l_matrix = self(obs)
        return l_matrix @ l_matrix.transpose(-2, -1)


class _ReplayBuffer:
    """Ring buffer of float32 tensors; actions stored in units of the half action range."""

    def __init__(self, obs_dim: int, act_dim: int, size: int) -> None:
        self.size = size
        self.obs = torch.zeros(size, obs_dim)
        self.actions = torch.zeros(size, act_dim)
        self.rewards = torch.zeros(size)
        self.next_obs = torch.zeros(size, obs_dim)
        self.terminated = torch.zeros(size)
        self.count = 0  # transitions ever added
        self.pos = 0

    def __len__(self) -> int:
        return min(self.count, self.size)

    def add(
        self, obs: NDArray[Any], action: NDArray[Any], reward: float, next_obs: NDArray[Any], terminated: bool
    ) -> None:
        i = self.pos
        self.obs[i] = torch.as_tensor(obs, dtype=torch.float32)
        self.actions[i] = torch.as_tensor(action, dtype=torch.float32)
        self.rewards[i] = float(reward)
        self.next_obs[i] = torch.as_tensor(next_obs, dtype=torch.float32)
        self.terminated[i] = float(terminated)
        self.pos = (self.pos + 1) % self.size
        self.count += 1

    def sample(
        self, batch_size: int, rng: np.random.Generator, recent: int = 0, window: int = 1
    ) -> tuple[torch.Tensor, ...]:
        """Uniform minibatch; with `recent` > 0 that many rows come from the last `window` transitions."""
        n = len(self)
        if recent > 0:
            back = rng.integers(1, min(window, n) + 1, size=recent)  # 1 = the newest transition
            rows = np.concatenate([rng.integers(0, n, size=batch_size - recent), (self.pos - back) % self.size])
        else:
            rows = rng.integers(0, n, size=batch_size)
        idx = torch.as_tensor(rows)
        return self.obs[idx], self.actions[idx], self.rewards[idx], self.next_obs[idx], self.terminated[idx]

    def state(self) -> dict[str, Any]:
        n = len(self)
        return {
            "size": self.size, "count": self.count, "pos": self.pos, "obs": self.obs[:n].clone(),
            "actions": self.actions[:n].clone(), "rewards": self.rewards[:n].clone(),
            "next_obs": self.next_obs[:n].clone(), "terminated": self.terminated[:n].clone(),
        }

    def restore(self, state: dict[str, Any]) -> None:
        n = state["obs"].shape[0]
        for name in ("obs", "actions", "rewards", "next_obs", "terminated"):
            getattr(self, name)[:n] = state[name]
        self.count, self.pos = int(state["count"]), int(state["pos"])


class NAF(CommandTracker, Agent[NAFBaseConfig]):
    """Single-network NAF (Gu et al. 2016) behind the SB3-style agent interface."""

    algorithm: ClassVar[str] = "naf"
    config_class: ClassVar[type[BaseModel]] = NAFConfig
    twin: ClassVar[bool] = False
    offline_report_every: ClassVar[int] = 50  # gradient steps between offline progress callbacks

    def __init__(self, config: NAFBaseConfig | None = None, seed: int | None = None) -> None:
        super().__init__(config, seed)
        self.torch_gen = torch.Generator().manual_seed(seed if seed is not None else int(self.rng.integers(2**31)))
        self.obs_dim: int | None = None
        self.action_high: NDArray[np.float64] | None = None
        self.obs_low: NDArray[np.float64] | None = None  # observation box, for the command tracking
        self.obs_high: NDArray[np.float64] | None = None
        self.network: NAFNetwork | None = None  # online networks (two for NAF2), member 0 acts
        self.target: NAFNetwork | None = None
        self.optimizer: torch.optim.Optimizer | None = None
        self.buffer: _ReplayBuffer | None = None
        self.episodes = 0
        self._seeded_env = False
        self._params: list[torch.Tensor] = []
        self._target_params: list[torch.Tensor] = []
        self._ridge: tuple[int, NDArray[np.float64] | None] | None = None  # (buffer count, theta) of the last fit

    # -- set-up ---------------------------------------------------------------------------------
    def _build(self, observation_space: spaces.Box, action_space: spaces.Box) -> None:
        """The networks, their targets, the optimiser and the replay buffer for these spaces."""
        high = np.asarray(action_space.high, dtype=np.float64).reshape(-1)
        if not np.allclose(np.asarray(action_space.low, dtype=np.float64).reshape(-1), -high) or np.any(high <= 0):
            raise ValueError("NAF needs a symmetric action box (low = -high)")
        obs_dim = int(np.prod(observation_space.shape))
        self.obs_dim, self.action_high = obs_dim, high
        self.obs_low = np.asarray(observation_space.low, dtype=np.float64).reshape(-1)
        self.obs_high = np.asarray(observation_space.high, dtype=np.float64).reshape(-1)
        act_dim = high.size
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(int(self.rng.integers(2**31)))
            members = 2 if self.twin else 1
            bounds = (self.obs_low, self.obs_high)
            self.network = NAFNetwork(obs_dim, act_dim, self.config, members, *bounds)
            self.target = NAFNetwork(obs_dim, act_dim, self.config, members, *bounds)
            self.target.load_state_dict(self.network.state_dict())
            self.target.requires_grad_(False)
            # One Adam over both twins equals one Adam each (Adam is element-wise).
            self.optimizer = torch.optim.Adam(self.network.parameters(), lr=self.config.learning_rate, foreach=True)
            self._params = list(self.network.parameters())
            self._target_params = list(self.target.parameters())
        self.buffer = _ReplayBuffer(obs_dim, act_dim, self.config.buffer_size)

    def _require_setup(self) -> tuple[_ReplayBuffer, NDArray[np.float64]]:
        if self.buffer is None or self.action_high is None:
            raise RuntimeError("the agent has no networks yet: call learn(env, ...) or setup(obs_space, action_space)")
        return self.buffer, self.action_high

    def _nets(self) -> tuple[NAFNetwork, NAFNetwork, torch.optim.Optimizer]:
        if self.network is None or self.target is None or self.optimizer is None:
            raise RuntimeError("the agent has no networks yet: call learn(env, ...) or setup(obs_space, action_space)")
        return self.network, self.target, self.optimizer

    # -- acting ---------------------------------------------------------------------------------
    def _mu(self, observation: NDArray[Any]) -> NDArray[np.float64]:
        obs = torch.as_tensor(np.asarray(observation, dtype=np.float32)).reshape(-1, self.obs_dim or 1)
        network, _, _ = self._nets()
        with torch.no_grad():
            _, mu, _ = network(obs)
        return np.clip(mu[0].numpy().astype(np.float64), -1.0, 1.0)

    def _tracking(self) -> tuple[bool, float]:
        return self.config.track_commands, self.config.command_tolerance

    def _command_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        _, high = self._require_setup()
        low_obs = self.obs_low if self.obs_low is not None else np.full(high.shape, -np.inf)
        high_obs = self.obs_high if self.obs_high is not None else np.full(high.shape, np.inf)
        return high, low_obs, high_obs

    def _start_state(self, obs: NDArray[Any], info: dict[str, Any]) -> NDArray[np.float64]:
        """An episode starts from the command the env really sent when it says so (`track_commands`):
        a stale reset read-back would otherwise start the tracking in the wrong place."""
        if self.config.track_commands and "commanded_state" in info:
            return np.asarray(info["commanded_state"], dtype=np.float64)
        return np.asarray(obs, dtype=np.float64)

    def predict(
        self,
        observation: NDArray[np.float32],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]:
        """SB3-style. With `track_commands`, `state` is (command before the last action, command now)
        as the last call returned it: pass it back each step (None, or episode_start True, at the start
        of an episode: the observation is then taken as the command). Otherwise the state is None."""
        _, high = self._require_setup()
        obs = np.asarray(observation, dtype=np.float32)
        acting_on = self.acting_on(obs, state, episode_start)
        mu = self._mu(acting_on)
        if not deterministic:
            sigma = self.config.noise_at(self.steps, self.episodes)
            mu = np.clip(mu + sigma * self.rng.standard_normal(mu.shape), -1.0, 1.0)
        action = (mu * high).astype(np.float32)
        if deterministic and self.config.aim_above is not None:
            rate = self._fitted_landscape()
            if rate is not None:
                _, low_obs, high_obs = self._command_bounds()
                settings = np.asarray(acting_on, np.float64).reshape(action.shape)
                action = aimed_actions(settings, action, rate, self.config.aim_above, high, low_obs, high_obs,
                                       self.next_command).astype(np.float32)
        action = action[0] if obs.ndim == 1 else action
        return action, self.tracked_state(acting_on, action)

    def _fitted_landscape(self) -> Callable[[NDArray[np.float64]], NDArray[np.float64]] | None:
        """The reward -(1 - I) of a ridge with pedestal fitted to the buffer's newest `AIM_FIT_ROWS` one-step rows
        (refitted when the buffer has grown); None while they are fewer than five per parameter."""
        buffer, high = self._require_setup()
        if self._ridge is None or self._ridge[0] != buffer.count:
            rows = min(len(buffer), AIM_FIT_ROWS)
            newest = torch.as_tensor((buffer.pos - rows + np.arange(rows)) % buffer.size)  # oldest first
            states = buffer.next_obs[newest].double().numpy()
            intensity = 1.0 + buffer.rewards[newest].double().numpy()
            theta = None
            if len(intensity) >= 5 * ridge_size(high.size, pedestal=True):
                _, low_obs, high_obs = self._command_bounds()
                theta, _ = fit_landscape(states, intensity, self.seed or 0, pedestal=True, restarts=5,
                                         center_bounds=(low_obs, high_obs))
            self._ridge = (buffer.count, theta)
        theta = self._ridge[1]
        return None if theta is None else (lambda x: ridge_intensity(x, theta) - 1.0)

    # -- learning -------------------------------------------------------------------------------
    def transform_reward(self, rewards: torch.Tensor) -> torch.Tensor:
        """sign(r) |r|^p (reward_power), before scaling and discounting."""
        if self.config.reward_power != 1.0:
            rewards = torch.sign(rewards) * rewards.abs().pow(self.config.reward_power)
        return rewards

    def _td_target(self, rewards: torch.Tensor, next_obs: torch.Tensor, terminated: torch.Tensor) -> torch.Tensor:
        """r + gamma (1 - terminated) min_i V_targ,i(s'): the min is over the twins (a no-op for NAF)."""
        _, target, _ = self._nets()
        with torch.no_grad():
            next_v = target(next_obs)[0].min(dim=0).values  # clipped double Q
            rewards = self.transform_reward(rewards)
            return self.config.reward_scale * rewards + self.config.gamma * (1.0 - terminated) * next_v

    def _replayed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        """NAF: the actions as stored. NAF2 overrides this with target smoothing."""
        return actions

    def update(self) -> dict[str, float]:
        """One gradient step of every network on one minibatch, then the Polyak update of the targets."""
        buffer, _ = self._require_setup()
        network, _, optimizer = self._nets()
        c = self.config
        recent = round(c.recent_fraction * c.batch_size)
        obs, actions, rewards, next_obs, terminated = buffer.sample(c.batch_size, self.rng, recent, c.recent_window)
        target = self._td_target(rewards, next_obs, terminated)
        q, _ = network.q_value(obs, self._replayed_actions(actions))
        loss = (q - target).pow(2).mean(dim=-1).sum()  # each twin regresses to the same target
        optimizer.zero_grad()
        loss.backward()
        if self.config.grad_clip is not None:
            nn.utils.clip_grad_norm_(self._params, self.config.grad_clip)
        optimizer.step()
        with torch.no_grad():
            torch._foreach_lerp_(self._target_params, self._params, 1.0 - self.config.polyak)
        self.updates += 1
        return {"loss": float(loss.detach()) / network.members, "target_mean": float(target.mean())}

    def clear_transitions(self) -> None:
        """An empty replay buffer of the same size; networks, targets and optimiser stay."""
        _, high = self._require_setup()
        assert self.obs_dim is not None
        self.buffer = _ReplayBuffer(self.obs_dim, high.size, self.config.buffer_size)
        self._ridge = None

    def add_transitions(self, data: Transitions) -> None:
        """Put recorded transitions (actions in env units) into the replay buffer; with `track_commands`
        the commanded settings are the states, when the data has them (a stale read-back is not where
        the machine was)."""
        buffer, high = self._require_setup()
        self._check_width(data)
        obs, next_obs = data.states(self.config.track_commands)
        scaled = np.clip(data.actions / high, -1.0, 1.0)
        for i in range(len(data)):
            buffer.add(obs[i], scaled[i], float(data.rewards[i]), next_obs[i], bool(data.terminated[i]))

    def pretrain(self, transitions: Transitions | None = None, gradient_steps: int = 1000) -> dict[str, float]:
        """Offline training: add `transitions` (if given), then `gradient_steps` updates on the buffer."""
        buffer, _ = self._require_setup()
        if transitions is not None:
            self.add_transitions(transitions)
        if len(buffer) == 0:
            raise ValueError("pretraining needs transitions: the replay buffer is empty")
        metrics: dict[str, float] = {}
        with self.computing():
            for _ in range(gradient_steps):
                metrics = self.update()
        return metrics

    def learn_offline(self, data: Transitions, budget: int, callback: Callback | None = None) -> Self:
        """`budget` gradient steps on the replay buffer after adding `data`; the callback runs every
        `offline_report_every` steps (and after the last)."""
        if budget < 0:
            raise ValueError("budget must be >= 0")
        if len(data):
            self.add_transitions(data)
        done = 0
        while done < budget:
            n = min(self.offline_report_every, budget - done)
            metrics = self.pretrain(None, gradient_steps=n)
            done += n
            if callback is not None and not callback(self, Progress(done, budget, 0, 0.0, {}, dict(metrics))):
                break
        return self

    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        """Online training for at most `budget` real steps; the callback runs after every step."""
        if budget < 0:
            raise ValueError("budget must be >= 0")
        self.setup(env.observation_space, env.action_space)
        buffer, high = self._require_setup()
        if self.seed is not None and not self._seeded_env:
            obs, info = env.reset(seed=self.seed)
            env.action_space.seed(self.seed)
            self._seeded_env = True
        else:
            obs, info = env.reset()
        track = self.config.track_commands
        state = self._start_state(obs, info)  # what the agent acts on and learns from
        start_steps = self.steps
        metrics: dict[str, float] = {}
        while self.steps - start_steps < budget:
            tick = time.perf_counter()
            if self.steps < self.config.warmup_steps:
                action = self.rng.uniform(-1.0, 1.0, size=high.size)
            else:
                mu = self._mu(state)[0]
                sigma = self.config.noise_at(self.steps, self.episodes)
                action = np.clip(mu + sigma * self.rng.standard_normal(high.size), -1.0, 1.0)
            self.compute_seconds += time.perf_counter() - tick
            sent = (action * high).astype(np.float32)
            next_obs, reward, terminated, truncated, info = env.step(sent)
            if self.config.reward_from_estimate and info.get("confirmation") is not None:
                # exact readings (the noise-free simulator) confirm with the reading itself: no change
                shift = float(info["estimate"]) - float(info["intensity"])
                reward = float(reward) + shift if shift else reward
            if track and "commanded_state" in info:  # a Beamtune env says what it really sent
                next_state = np.asarray(info["commanded_state"], dtype=np.float64)
            elif track:
                next_state = self.resync(state, self.next_command(state, sent), next_obs)
            else:
                next_state = np.asarray(next_obs, dtype=np.float64)
            if info.get("learnable", True):  # False: the safety layer paused this step (beam off), not trusted
                buffer.add(state, action, float(reward), next_state, bool(terminated))
            self.steps += 1
            tick = time.perf_counter()
            if self.steps >= self.config.warmup_steps and len(buffer) >= 1:
                for _ in range(self.config.gradient_steps):
                    metrics = self.update()
            self.compute_seconds += time.perf_counter() - tick
            if terminated or truncated:
                self.episodes += 1
                obs, start_info = env.reset()  # `info` stays the step's, for the callback
                state = self._start_state(obs, start_info)
            else:
                state = next_state
            if callback is not None:
                metrics["noise_sigma"] = self.config.noise_at(self.steps, self.episodes)
                progress = Progress(
                    steps=self.steps - start_steps, budget=budget, episodes=self.episodes,
                    last_reward=float(reward), last_info=dict(info), metrics=dict(metrics),
                )
                if not callback(self, progress):
                    break
        return self

    # -- checkpoints ----------------------------------------------------------------------------
    def save(self) -> bytes:
        """Config, networks, targets, optimisers, replay buffer and RNG states, as bytes."""
        state: dict[str, Any] = {
            "format": CHECKPOINT_FORMAT,
            "algorithm": self.algorithm,
            "config": self.config.model_dump_json(),
            "seed": self.seed,
            "counters": [self.steps, self.episodes, self.updates],
            "compute_seconds": float(self.compute_seconds),
            "rng": json.dumps(self.rng.bit_generator.state),
            "torch_gen": self.torch_gen.get_state(),
        }
        if self.is_setup:
            buffer, high = self._require_setup()
            state.update(
                obs_dim=self.obs_dim,
                action_high=torch.as_tensor(high),
                obs_low=torch.as_tensor(self.obs_low if self.obs_low is not None else np.zeros(self.obs_dim or 0)),
                obs_high=torch.as_tensor(self.obs_high if self.obs_high is not None else np.ones(self.obs_dim or 0)),
                network=self._nets()[0].state_dict(),
                target=self._nets()[1].state_dict(),
                optimizer=self._nets()[2].state_dict(),
                buffer=buffer.state(),
            )
        out = io.BytesIO()
        torch.save(state, out)
        return out.getvalue()

    @classmethod
    def load(cls, data: bytes) -> Self:
        """Restore an agent saved by `save` (tensors and plain data only: weights_only loading)."""
        try:
            state = torch.load(io.BytesIO(data), weights_only=True)
        except Exception as exc:
            raise ValueError(f"not a {cls.algorithm} checkpoint: {exc}") from None
        if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"not a {cls.algorithm} checkpoint (unknown format)")
        if state["algorithm"] != cls.algorithm:
            raise ValueError(f"checkpoint is for '{state['algorithm']}', not '{cls.algorithm}'")
        config = cast(NAFBaseConfig, cls.config_class.model_validate_json(state["config"]))
        agent = cls(config=config, seed=state["seed"])
        agent.steps, agent.episodes, agent.updates = (int(x) for x in state["counters"])
        agent.compute_seconds = float(state.get("compute_seconds", 0.0))
        agent._seeded_env = True
        if "network" in state:
            high = state["action_high"].numpy()
            obs_dim = int(state["obs_dim"])
            low_obs = state["obs_low"].numpy() if "obs_low" in state else np.zeros(obs_dim)
            high_obs = state["obs_high"].numpy() if "obs_high" in state else np.ones(obs_dim)
            agent.setup(spaces.Box(low_obs, high_obs, dtype=np.float64), spaces.Box(-high, high, dtype=np.float64))
            network, target, optimizer = agent._nets()
            network.load_state_dict(state["network"])
            target.load_state_dict(state["target"])
            optimizer.load_state_dict(state["optimizer"])
            assert agent.buffer is not None
            agent.buffer.restore(state["buffer"])
        agent.rng.bit_generator.state = json.loads(state["rng"])
        agent.torch_gen.set_state(state["torch_gen"])
        return agent


class NAF2(NAF):
    """NAF2: twin networks with a min target, policy from network 1, target smoothing."""

    algorithm: ClassVar[str] = "naf2"
    config_class: ClassVar[type[BaseModel]] = NAF2Config
    twin: ClassVar[bool] = True

    def _replayed_actions(self, actions: torch.Tensor) -> torch.Tensor:
        config = self.config
        assert isinstance(config, NAF2Config)
        noise = torch.randn(actions.shape, generator=self.torch_gen) * config.smoothing_sigma
        noise = noise.clamp(-config.smoothing_clip, config.smoothing_clip)
        return (actions + noise).clamp(-1.0, 1.0)

