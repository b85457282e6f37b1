"""AE-DYNA: a model-free controller trained only on synthetic data from an anchored ensemble.

Paper §III.B-C. The loop, read top to bottom in `_run`:
1. a random walk on the real env (`initial_steps`),
2. fit the anchored ensemble (agents/dynamics.py) on all real data,
3. train the controller for an epoch of synthetic steps (agents/model_env.py),
   validate it on every member separately, and repeat while it improves on a majority
   of the members (so it never over-fits one wrong member),
4. run it on the real env, plus small Gaussian noise, for the next `batch_steps`,
5. back to 2, until the budget is spent or the callback says stop (solved, cancelled).

The model is refitted and the controller trained as soon as the last step of a batch
is recorded, before that step's callback: a verification at that step then sees the
controller that has learned from exactly the real steps counted so far.

AE-DYNA-SAC resets SAC after every refit (fresh exploration on the new model) and picks
one random member per synthetic episode; ME-TRPO keeps the TRPO policy across refits
(monotone improvement) and picks a random member per step.
Online, only real steps count as `Progress.steps`; offline (`learn_offline`: one model fit on the
data, then synthetic controller steps) the budget and the progress are controller steps. Data the
agent holds (`add_transitions`, a checkpoint) counts toward the random walk and the running batch,
so a resumed or re-trained agent refits at once instead of walking again. `compute_seconds` is the
wall time spent fitting models and training controllers, the cost the paper names as its weakness.
"""

from __future__ import annotations

import io
import json
import time
import zipfile
from collections.abc import Callable
from typing import Annotated, Any, ClassVar, Literal, Self, cast

import gymnasium as gym
import numpy as np
import torch
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, model_validator
from sb3_contrib import TRPO
from stable_baselines3 import SAC
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.logger import Logger

from agents.aim import AIM_POINTS, FinalApproachConfig, aimed_actions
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
    actuators_of,
    check_memory,
    mlp_parameters,
    refused,
)
from agents.data import Transitions, commanded_setting
from agents.dynamics import AnchoredEnsemble, EnsembleConfig, FloatArray
from agents.model_env import ModelVecEnv, UncertaintyMode, evaluate_on_members, unit_to_action


def quiet(controller: BaseAlgorithm) -> BaseAlgorithm:
    """A logger with no outputs: without one, every SB3 `learn` creates an empty /tmp/SB3-<time> folder,
    and AE-DYNA calls `learn` once per controller epoch (thousands of folders over a service's life)."""
    controller.set_logger(Logger(folder=None, output_formats=[]))
    return controller



class _Ticks(BaseCallback):
    """SB3's hook at every step of the controller's training on the model: the agent's `tick`."""

    def __init__(self, tick: Callable[[], None]) -> None:
        super().__init__()
        self._tick = tick

    def _on_step(self) -> bool:
        self._tick()
        return True

class AEDynaConfig(CommandTrackingConfig, FinalApproachConfig):
    """What both variants share: data acquisition, the synthetic env, the validation rule, the tracked commands
    and the final approach (both on, as measured: agents.base.CommandTrackingConfig, agents.aim.FinalApproachConfig)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    initial_steps: int = Field(100, ge=2, le=100_000, description="random-walk steps before the first fit (paper: 200)")
    batch_steps: int = Field(50, ge=1, le=100_000, description="real steps per batch (paper: 50; ME-TRPO 25)")
    exploration_noise: float = Field(0.1, ge=0, le=2, description="Gaussian std on real actions (unit actions)")
    epoch_steps: int = Field(2500, ge=1, le=10_000_000, description="synthetic steps per controller epoch")
    max_epochs: int = Field(6, ge=1, le=1000, description="controller epochs per model fit at most")
    n_envs: int = Field(16, ge=1, le=4096, description="synthetic episodes run at once")
    horizon: int = Field(10, ge=1, le=1000, description="synthetic episode length (paper: <= 10)")
    uncertainty: UncertaintyMode = "episode"
    validation_starts: int = Field(25, ge=1, le=10_000, description="synthetic validation episodes per member")
    terminate_above: float | None = Field(-0.05, description="reward ending an episode (I > 0.95); None: never")
    ensemble: EnsembleConfig = Field(default_factory=EnsembleConfig)

    @model_validator(mode="after")
    def _valid_as_a_whole(self, info: ValidationInfo) -> Self:
        """The fields together, before a run is created: a config that would exhaust a worker or fail in its
        first model fit is refused here, not after the random walk has moved the machine."""
        check_memory(self, self.memory_estimate(actuators_of(info)))
        self._check_fields()
        return self

    def _check_fields(self) -> None:
        """The first fit sees the `initial_steps` rows of the random walk; the validation split of them must leave
        every member a row to train on, or the fit has nothing to learn from."""
        rows, fraction = self.initial_steps, self.ensemble.validation_fraction
        held = self.ensemble.held_out(rows)
        if held >= rows:
            raise refused(type(self).__name__, ("ensemble", "validation_fraction"),
                          f"ensemble.validation_fraction {fraction:g} of the first fit's initial_steps = {rows} rows "
                          f"holds out {held}, leaving no row to train on; lower it below {1 - 0.5 / rows:g} or "
                          "raise initial_steps", fraction)

    def memory_estimate(self, actuators: int) -> list[MemoryPart]:
        """float32 bytes of the dynamics model for observation = action width `actuators` (agents.dynamics);
        the controllers add theirs. The largest batched prediction is the validation's (every member steps
        every member's `validation_starts` at once), the synthetic env's `n_envs` or the final approach's."""
        batch = max(self.ensemble.n_members * self.validation_starts, self.n_envs, AIM_POINTS)
        return self.ensemble.memory_estimate(actuators, actuators, batch)


class AEDynaSACConfig(AEDynaConfig):
    """AE-DYNA-SAC: SB3 SAC on the model, reset after each refit.

    Tuned on the simulator (benchmarks/decisions/006-ae-dyna-sac-tuning.md): one SAC update per
    synthetic sample works better than more samples per update, so one synthetic env; 1500-step
    epochs (paper: 2500), at most 6 per fit; gamma 0.95 for 10-step episodes.
    Synthetic episodes do not end at the threshold (`terminate_above` None): SAC then learns to
    stay on the peak, not to stop at the first state the model rates above 0.95. With the
    threshold the controllers stalled at I ~ 0.85-0.94 on the real machine (seed 0: unsolved
    in 300 steps; without it: solved at 250). An entropy target of -2 per action dimension (SB3: -1)
    lets the policy commit to full-size steps: shorter episodes at the same steps to solve.
    """

    terminate_above: float | None = Field(None, description="reward ending a synthetic episode; None: never")

    epoch_steps: int = Field(1500, ge=1, le=10_000_000, description="synthetic steps per controller epoch")
    max_epochs: int = Field(6, ge=1, le=1000, description="controller epochs per model fit at most")
    n_envs: int = Field(1, ge=1, le=4096, description="synthetic episodes run at once")
    learning_rate: float = Field(1e-3, gt=0, le=1)
    net_arch: list[LayerWidth] = Field(default_factory=lambda: [64, 64], min_length=1, max_length=MAX_LAYERS)
    batch_size: int = Field(128, ge=1, le=65_536)
    gradient_steps: int = Field(1, ge=1, le=1000, description="SAC updates per vectorised synthetic step")
    gamma: float = Field(0.95, gt=0, le=1)
    tau: float = Field(0.005, gt=0, le=1)
    learning_starts: int = Field(256, ge=0, le=MAX_STEPS)
    ent_coef: Annotated[float, Field(gt=0, le=100)] | Literal["auto"] = Field(
        "auto", description="SAC entropy weight, or 'auto' (tuned)")
    target_entropy_per_dim: float = Field(
        -2.0, ge=-100, le=100, description="SAC's entropy target (ent_coef 'auto') per action dimension; SB3: -1"
    )

    def _check_fields(self) -> None:
        """SAC preallocates a replay buffer of epoch_steps * max_epochs synthetic transitions.

        Not refused: `learning_starts` at or above them (online SAC, reset after every refit, would never update,
        but offline it trains for the whole budget in one go), nor an ME-TRPO epoch shorter than its rollout
        (SB3 collects the whole rollout anyway)."""
        super()._check_fields()
        per_fit = self.epoch_steps * self.max_epochs
        if per_fit > MAX_BUFFER:
            raise refused(type(self).__name__, ("epoch_steps",),
                          f"epoch_steps * max_epochs = {per_fit:,} synthetic transitions would be preallocated; "
                          f"at most {MAX_BUFFER:,}", self.epoch_steps)

    def memory_estimate(self, actuators: int) -> list[MemoryPart]:
        """The model's parts plus SAC's, in float32 bytes: the replay buffer SB3 preallocates (obs, next obs,
        action, reward, done, timeout per row), the actor, the two critics and their targets (parameters,
        gradients and Adam's two moments; the targets once) and one update's activations (actor, critics and
        targets forward, the actor and the critics backward): measured, a batch of 16,384 rows through 512 units
        grew a first fit's peak memory by about 20 floats per unit and row; counted as 24
        (benchmarks/decisions/043-configs-as-a-whole-and-local-writer.md)."""
        n, arch = actuators, list(self.net_arch)
        rows = max(max(self.epoch_steps * self.max_epochs, 1000) // self.n_envs, 1) * self.n_envs
        actor, critics = mlp_parameters([n, *arch, 2 * n]), 2 * mlp_parameters([2 * n, *arch, 1])
        return [
            *super().memory_estimate(actuators),
            MemoryPart("SAC's replay buffer", ("epoch_steps", "max_epochs"),
                       f"{rows:,} rows * (3 obs + 3) * 4 B", rows * (3 * n + 3) * FLOAT_BYTES),
            MemoryPart("SAC's networks", ("net_arch",), f"4 * {actor + critics:,} + {critics:,} parameters * 4 B",
                       (4 * (actor + critics) + critics) * FLOAT_BYTES),
            MemoryPart("one SAC update's activations", ("batch_size", "net_arch"),
                       f"batch_size * {sum(arch):,} units * 24 * 4 B", 24 * self.batch_size * sum(arch) * FLOAT_BYTES),
        ]


class METRPOConfig(AEDynaConfig):
    """ME-TRPO: sb3-contrib TRPO on the model, kept across refits; a random member per step."""

    batch_steps: int = Field(25, ge=1, le=100_000)
    uncertainty: UncertaintyMode = "step"
    epoch_steps: int = Field(10_000, ge=1, le=10_000_000)
    learning_rate: float = Field(1e-3, gt=0, le=1, description="value-function learning rate")
    net_arch: list[LayerWidth] = Field(default_factory=lambda: [64, 64], min_length=1, max_length=MAX_LAYERS)
    n_steps: int = Field(64, ge=2, le=100_000, description="rollout length per synthetic env and update")
    target_kl: float = Field(0.01, gt=0, le=1)
    gamma: float = Field(0.95, gt=0, le=1)
    log_std_init: float = Field(-1.0, ge=-5, le=2)

    def memory_estimate(self, actuators: int) -> list[MemoryPart]:
        """The model's parts plus TRPO's, in float32 bytes: SB3's rollout buffer of n_steps * n_envs rows (obs,
        action, reward, return, episode start, value, log-probability, advantage), the rollout as the policy step
        takes it (SB3's `get()` indexes a copy of obs, action, value, log-probability, advantage and return, then
        copies that into tensors), the policy step on the whole rollout at once and the policy and value
        networks (parameters, gradients, Adam's two moments).

        The policy step's coefficients are measured, not derived (the forward, the KL's gradient graph kept for
        the Hessian-vector products, the distributions and the line search's forwards): a first fit's peak memory
        grew by about 12 floats per policy unit and 38 per observation dimension and row, over 16,000-256,000
        rows and 16-512 units; counted here, with a margin, as 14 and 48
        (benchmarks/decisions/043-configs-as-a-whole-and-local-writer.md)."""
        n, arch = actuators, list(self.net_arch)
        rollout = self.n_steps * self.n_envs
        nets = mlp_parameters([n, *arch, n]) + mlp_parameters([n, *arch, 1]) + n  # + the action's log std
        return [
            *super().memory_estimate(actuators),
            MemoryPart("TRPO's rollout buffer", ("n_steps", "n_envs"), "n_steps * n_envs * (2 obs + 6) * 4 B",
                       rollout * (2 * n + 6) * FLOAT_BYTES),
            MemoryPart("TRPO's rollout as one batch", ("n_steps", "n_envs"),
                       "2 copies of n_steps * n_envs * (2 obs + 4) * 4 B", 2 * rollout * (2 * n + 4) * FLOAT_BYTES),
            MemoryPart("TRPO's policy step on the whole rollout", ("n_steps", "n_envs", "net_arch"),
                       f"n_steps * n_envs * (14 * {sum(arch):,} units + 48 * {n} obs) * 4 B",
                       rollout * (14 * sum(arch) + 48 * n) * FLOAT_BYTES),
            MemoryPart("TRPO's networks", ("net_arch",), f"4 * {nets:,} parameters * 4 B", 4 * nets * FLOAT_BYTES),
        ]


class _RealUnits:
    """An SB3 controller (acting in [-1, 1]) seen in the real env's action units."""

    def __init__(self, controller: BaseAlgorithm, action_space: gym.spaces.Box) -> None:
        self.controller = controller
        self.action_space = action_space

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        unit, _ = self.controller.predict(observation, deterministic=deterministic)
        return unit_to_action(unit, self.action_space).astype(np.float32), None


def _box_json(space: gym.spaces.Box) -> dict[str, list[float]]:
    return {"low": np.asarray(space.low, dtype=float).tolist(), "high": np.asarray(space.high, dtype=float).tolist()}


def _box(d: dict[str, list[float]]) -> gym.spaces.Box:
    return gym.spaces.Box(np.asarray(d["low"], np.float32), np.asarray(d["high"], np.float32), dtype=np.float32)


def spaces_from_data(data: Transitions) -> tuple[gym.spaces.Box, gym.spaces.Box]:
    """The FERMI convention read off a dataset with no env at hand: states in [0, 1] (or the data's
    range) and symmetric action limits at the largest action seen."""
    both = np.concatenate([data.obs, data.next_obs])
    low = np.minimum(both.min(axis=0), 0.0) if both.min() >= 0 else both.min(axis=0)
    high = np.maximum(both.max(axis=0), 1.0) if both.max() <= 1 else both.max(axis=0)
    m = np.abs(data.actions).max(axis=0)
    return (gym.spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32),
            gym.spaces.Box((-m).astype(np.float32), m.astype(np.float32), dtype=np.float32))


class AEDyna(CommandTracker, Agent[AEDynaConfig]):
    """The shared loop; subclasses choose the controller and whether it is reset on refit."""

    config_class: ClassVar[type[BaseModel]] = AEDynaConfig
    controller_class: ClassVar[type[BaseAlgorithm]]
    reset_controller: ClassVar[bool]
    algorithm: ClassVar[str] = "ae-dyna"

    def __init__(self, config: AEDynaConfig | None = None, seed: int | None = None) -> None:
        super().__init__(config, seed)
        self.model: AnchoredEnsemble | None = None
        self.controller: BaseAlgorithm | None = None
        self.model_env: ModelVecEnv | None = None
        self.data: Transitions | None = None  # every real transition learned from, states as learned
        self._pending: list[tuple[Any, ...]] = []  # rows of the running batch, not yet in `data`
        self.since_fit = 0  # real steps taken (learnable or not) and rows added since the last model fit
        self.fits = 0
        self.history: list[dict[str, Any]] = []  # per fit: data size, model losses, member scores, epochs

    # -- the controller (subclasses) ---------------------------------------------------------------
    def _new_controller(self, env: ModelVecEnv, seed: int) -> BaseAlgorithm:
        raise NotImplementedError

    # -- set-up ------------------------------------------------------------------------------------
    def _build(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box) -> None:
        obs_dim, act_dim = int(np.prod(observation_space.shape)), int(np.prod(action_space.shape))
        self.data = Transitions.empty(obs_dim, act_dim)
        obs_bounds: tuple[FloatArray, FloatArray] | None = (
            np.asarray(observation_space.low, float), np.asarray(observation_space.high, float))
        if obs_bounds is not None and not (np.all(np.isfinite(obs_bounds[0])) and np.all(np.isfinite(obs_bounds[1]))):
            obs_bounds = None  # infinite boxes: bounds from the data
        act_bounds = (np.asarray(action_space.low, float), np.asarray(action_space.high, float))
        self.model = AnchoredEnsemble(obs_dim, act_dim, self.config.ensemble, seed=int(self.rng.integers(2**31)),
                                      obs_bounds=obs_bounds, action_bounds=act_bounds)

    def _spaces(self) -> tuple[gym.spaces.Box, gym.spaces.Box]:
        if self.observation_space is None or self.action_space is None:
            raise RuntimeError(f"the {self.algorithm} agent has no spaces yet: call setup(obs_space, action_space) "
                               "or learn(env, ...) first")
        return self.observation_space, self.action_space

    # -- data --------------------------------------------------------------------------------------
    def _all_data(self) -> Transitions:
        """`data` with the running batch's rows folded in (a checkpoint and a fit see every row)."""
        assert self.data is not None
        if self._pending:
            cols = list(zip(*self._pending, strict=True))
            batch = Transitions(
                np.asarray(cols[0], np.float64), np.asarray(cols[1], np.float64), np.asarray(cols[2], np.float64),
                np.asarray(cols[3], np.float64), np.asarray(cols[4], bool), np.asarray(cols[5], bool),
            )
            self.data = self.data.concat(batch)
            self._pending = []
        return self.data

    def clear_transitions(self) -> None:
        """No real data left (the ensemble and the controller stay); the next learn refits on what is added."""
        observation_space, action_space = self._spaces()
        self.data = Transitions.empty(int(np.prod(observation_space.shape)), int(np.prod(action_space.shape)))
        self._pending = []
        self.since_fit = 0

    def add_transitions(self, data: Transitions) -> None:
        """Recorded transitions into the model's data (with `track_commands`, their commanded settings
        as the states when known); the next `learn` / `learn_offline` refits on them."""
        self._check_width(data)
        if not len(data):
            return
        obs, next_obs = data.states(self.config.track_commands)
        learned = Transitions(obs, data.actions, data.rewards, next_obs, data.terminated, data.truncated)
        self.data = self._all_data().concat(learned)
        self.since_fit += len(data)

    def _rows_to_next_fit(self) -> int:
        """Real steps (or added rows) still to go before the next refit: the random walk first, then a batch.

        A batch is counted in real steps, not in learnable rows: a frozen reading or a step the safety
        layer paused (not learned from) would otherwise push every later refit off the 50-step grid, and
        the verification at step 200 would see the controller fitted at 150 (measured on the twin)."""
        if self.fits == 0:
            return self.config.initial_steps - max(len(self._all_data()), self.since_fit)
        return self.config.batch_steps - self.since_fit

    # -- the model-based part ------------------------------------------------------------------------
    def _fit_model(self) -> dict[str, float]:
        """Refit the ensemble on all data; a new (AE-DYNA-SAC) or the kept (ME-TRPO) controller."""
        assert self.model is not None
        observation_space, action_space = self._spaces()
        c = self.config
        with self.computing():
            t0 = time.perf_counter()
            d = self._all_data()
            if len(d) < 2:
                raise ValueError(f"{self.algorithm} needs at least 2 transitions to fit its model, has {len(d)}")
            reports = self.model.fit(d.obs, d.actions, d.rewards, d.next_obs, tick=lambda: self.tick("model_fit"))
            starts = np.concatenate([d.obs, d.next_obs])
            if self.model_env is None:
                self.model_env = ModelVecEnv(self.model, starts, observation_space, action_space,
                                             num_envs=c.n_envs, horizon=c.horizon, terminate_above=c.terminate_above,
                                             uncertainty=c.uncertainty, seed=int(self.rng.integers(2**31)))
            else:
                self.model_env.set_starts(starts)
            if self.controller is not None and self.controller.get_env() is None:
                self.controller.set_env(self.model_env)  # a kept controller restored from a checkpoint
            self.fits += 1
            self.since_fit = 0
            if self.controller is None or self.reset_controller:
                self.controller = quiet(self._new_controller(self.model_env, int(self.rng.integers(2**31))))
        return {"data": float(len(d)), "fit_seconds": time.perf_counter() - t0,
                "model_val_mse": float(np.mean([np.mean(r.val_mse) for r in reports.values()]))}

    def _controller_ticks(self) -> BaseCallback | None:
        """The controller's training on the model reports its phase and stops on request (`Agent.tick`)."""
        return None if self.interrupt_hook is None else _Ticks(lambda: self.tick("controller"))

    def _validate(self, val_starts: FloatArray) -> FloatArray:
        """The controller's mean return on every member separately (the paper's validation)."""
        assert self.model is not None and self.controller is not None
        _, action_space = self._spaces()
        c = self.config
        policy = _RealUnits(self.controller, action_space)
        return evaluate_on_members(policy, self.model, val_starts, action_space, c.horizon, c.terminate_above)

    def _val_starts(self) -> FloatArray:
        d = self._all_data()
        starts = np.concatenate([d.obs, d.next_obs])
        return starts[self.rng.integers(len(starts), size=self.config.validation_starts)]

    def _fit_and_train(self, max_epochs: int | None = None) -> dict[str, float]:
        """Refit the ensemble on all data, then train the controller epoch by epoch on it while it
        improves on a majority of the members."""
        summary = self._fit_model()
        assert self.model is not None and self.controller is not None
        c = self.config
        with self.computing():
            t0 = time.perf_counter()
            val_starts = self._val_starts()
            best = self._validate(val_starts)
            majority = self.model.config.n_members // 2 + 1
            epochs = 0
            for _ in range(max_epochs or c.max_epochs):
                self.controller.learn(total_timesteps=c.epoch_steps, reset_num_timesteps=False,
                                      callback=self._controller_ticks())
                self.updates += c.epoch_steps
                epochs += 1
                scores = self._validate(val_starts)
                improved = int(np.sum(scores > best))
                best = np.maximum(best, scores)
                if improved < majority:
                    break  # no longer improving on most members: time for real data
        summary.update(train_seconds=time.perf_counter() - t0, controller_epochs=float(epochs),
                       member_score_mean=float(np.mean(best)))
        self.history.append(summary)
        return summary

    # -- acting ------------------------------------------------------------------------------------
    def _tracking(self) -> tuple[bool, float]:
        return self.config.track_commands, self.config.command_tolerance

    def _command_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        observation_space, action_space = self._spaces()
        return (np.asarray(action_space.high, np.float64), np.asarray(observation_space.low, np.float64),
                np.asarray(observation_space.high, np.float64))

    def _aimed(self, settings: NDArray[Any], actions: NDArray[Any]) -> NDArray[np.float64]:
        """The final approach (`aim_above`): where the model rates the best setting within one step at least
        `aim_above`, the step to that setting; elsewhere the policy's step.

        Why: the confirmed success needs the top of the ridge (per attempt 81 % confirm at the twin's peak,
        39 % at I = 1.00), and a policy trained on synthetic episodes lands near the top but not on it,
        while the model it was trained on has the top as a fitted parameter (agents.aim)."""
        c = self.config
        model = self.model
        if c.aim_above is None or model is None or not model.fitted or model.reward_net is None:
            return np.asarray(actions, np.float64)
        max_action, low, high = self._command_bounds()
        return aimed_actions(settings, actions, lambda x: model.predict_reward(x).mean(axis=0), c.aim_above,
                             max_action, low, high, self.next_command)

    def predict(self, observation: NDArray[np.float32], state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[NDArray[np.float32], Any]:
        """SB3-style. With `track_commands`, `state` is the tracked command (agents.base.CommandTracker):
        pass it back each step; otherwise it is None."""
        if self.controller is None or self.action_space is None:
            # Untrained: stay where we are (a zero change is always inside the limits).
            shape = np.shape(observation)
            zero = np.zeros(shape, dtype=np.float32)  # obs and action dims agree at FERMI
            return zero, (self.tracked_state(np.asarray(observation), zero) if self.is_setup else None)
        acting_on = self.acting_on(observation, state, episode_start)
        action, _ = _RealUnits(self.controller, self.action_space).predict(acting_on, deterministic=deterministic)
        action = self._aimed(acting_on, action).astype(np.float32)
        return action, self.tracked_state(acting_on, action)

    def _explore(self, obs: NDArray[np.float32]) -> NDArray[np.float64]:
        _, action_space = self._spaces()
        if self.controller is None:
            return action_space.sample().astype(np.float64)
        unit, _ = self.controller.predict(obs, deterministic=True)
        unit = unit + self.rng.normal(0.0, self.config.exploration_noise, size=np.shape(unit))
        return unit_to_action(unit, action_space)

    # -- online training ---------------------------------------------------------------------------
    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        """Online: random walk, then batches of real steps between refits. Data the agent already holds
        (a checkpoint, `add_transitions`) counts toward the random walk and the running batch."""
        if budget < 1:
            raise ValueError("budget must be >= 1 real step")
        self.setup(env.observation_space, env.action_space)
        observation_space, action_space = self._spaces()
        action_space.seed(int(self.rng.integers(2**31)))
        c = self.config
        obs, info = env.reset(seed=int(self.rng.integers(2**31)))
        command = np.asarray(info.get("commanded_state", obs), np.float64)  # what the env last sent (track_commands)
        low, high = observation_space.low, observation_space.high
        steps, episodes = 0, 0
        if self._rows_to_next_fit() <= 0:  # enough data before the first step (stored, or a resumed tail)
            self._fit_and_train()
        while steps < budget:
            with self.computing():
                action = self._explore((command if c.track_commands else obs).astype(np.float32))
            next_obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
            if c.track_commands:
                next_command = (np.asarray(info["commanded_state"], np.float64) if "commanded_state" in info  # sent
                                else commanded_setting(command, action, action_space.low, action_space.high, low,
                                                       high))
                row = (command, action, float(reward), next_command, bool(terminated), bool(truncated))
            else:
                next_command = np.asarray(next_obs, np.float64)
                row = (obs, action, float(reward), next_obs, bool(terminated), bool(truncated))
            if info.get("learnable", True):  # like NAF: a step the safety layer paused is not learned from
                self._pending.append(row)
            self.since_fit += 1
            steps += 1
            self.steps += 1
            if terminated or truncated:
                episodes += 1
                obs, start_info = env.reset()  # `info` stays the step's, for the callback
                command = np.asarray(start_info.get("commanded_state", obs), np.float64)
            else:
                obs, command = next_obs, next_command
            metrics: dict[str, float] = {"compute_seconds": self.compute_seconds}
            if self._rows_to_next_fit() <= 0 or (steps == budget and self.since_fit > 0):
                metrics.update(self._fit_and_train())
            if callback is not None and not callback(
                self, Progress(steps, budget, episodes, float(reward), dict(info), metrics)
            ):
                break
        self._all_data()
        return self

    # -- offline training ---------------------------------------------------------------------------
    def learn_offline(self, data: Transitions, budget: int, callback: Callback | None = None) -> Self:
        """Fit the model on all data (after adding `data`), then `budget` synthetic controller steps on it,
        in epochs of `epoch_steps`, each validated on every member (the callback sees the scores).

        Without `setup`, the spaces are read off the data (`spaces_from_data`)."""
        if budget < 0:
            raise ValueError("budget must be >= 0")
        if not self.is_setup:
            if not len(data):
                raise ValueError("offline training of an agent without spaces needs transitions")
            self.setup(*spaces_from_data(data))
        self.add_transitions(data)
        summary = self._fit_model()
        assert self.controller is not None
        val_starts = self._val_starts()
        done = 0
        while done < budget:
            n = min(self.config.epoch_steps, budget - done)
            with self.computing():
                self.controller.learn(total_timesteps=n, reset_num_timesteps=False, callback=self._controller_ticks())
                scores = self._validate(val_starts)
            done += n
            self.updates += n
            summary.update(member_score_mean=float(np.mean(scores)), member_score_min=float(np.min(scores)),
                           compute_seconds=self.compute_seconds)
            if callback is not None and not callback(self, Progress(done, budget, 0, 0.0, {}, dict(summary))):
                break
        self.history.append({**summary, "offline_steps": float(done)})
        return self

    # -- persistence -------------------------------------------------------------------------------
    def save(self) -> bytes:
        """A zip of JSON, a tensors-only torch file, an SB3 zip and npz arrays: nothing that runs code on load."""
        buf = io.BytesIO()
        with zipfile.ZipFile(buf, "w", zipfile.ZIP_DEFLATED) as z:
            meta: dict[str, Any] = {
                "algorithm": self.algorithm,
                "config": self.config.model_dump(mode="json"),
                "seed": self.seed,
                "compute_seconds": self.compute_seconds,
                "counters": [self.steps, self.updates, self.since_fit],
                "rng": self.rng.bit_generator.state,
                "fits": self.fits,
                "history": self.history,
            }
            if self.observation_space is not None and self.action_space is not None:
                meta["observation_space"] = _box_json(self.observation_space)
                meta["action_space"] = _box_json(self.action_space)
            z.writestr("meta.json", json.dumps(meta))
            if self.model is not None:
                tensors = io.BytesIO()
                torch.save(self.model.state_dict(), tensors)
                z.writestr("model.pt", tensors.getvalue())
            if self.controller is not None:
                ctrl = io.BytesIO()
                self.controller.save(ctrl, exclude=["env", "replay_buffer", "rollout_buffer"])
                z.writestr("controller.zip", ctrl.getvalue())
            if self.data is not None:
                data = self._all_data()
                arrays = io.BytesIO()
                np.savez(arrays, **{k: getattr(data, k) for k in
                                    ("obs", "actions", "rewards", "next_obs", "terminated", "truncated")})
                z.writestr("data.npz", arrays.getvalue())
        return buf.getvalue()

    @classmethod
    def load(cls, data: bytes) -> Self:
        try:
            z = zipfile.ZipFile(io.BytesIO(data))
            meta = json.loads(z.read("meta.json"))
        except (zipfile.BadZipFile, KeyError, json.JSONDecodeError) as exc:
            raise ValueError(f"not a saved {cls.algorithm} agent: {exc}") from None
        if meta.get("algorithm") != cls.algorithm:
            raise ValueError(f"saved agent is '{meta.get('algorithm')}', not '{cls.algorithm}'")
        agent = cls(cast(AEDynaConfig, cls.config_class.model_validate(meta["config"])), seed=meta["seed"])
        agent.compute_seconds = float(meta["compute_seconds"])
        if "counters" in meta:
            agent.steps, agent.updates, agent.since_fit = (int(x) for x in meta["counters"])
        if "rng" in meta:
            agent.rng.bit_generator.state = meta["rng"]
        agent.fits = int(meta["fits"])
        agent.history = list(meta["history"])
        names = set(z.namelist())
        if "observation_space" in meta:
            agent.setup(_box(meta["observation_space"]), _box(meta["action_space"]))
        if "model.pt" in names and agent.model is not None:
            state = torch.load(io.BytesIO(z.read("model.pt")), weights_only=True)
            agent.model.load_state_dict(state)
        if "data.npz" in names:
            with np.load(io.BytesIO(z.read("data.npz")), allow_pickle=False) as f:
                agent.data = Transitions(f["obs"], f["actions"], f["rewards"], f["next_obs"], f["terminated"],
                                         f["truncated"])
        if "controller.zip" in names:
            agent.controller = quiet(cls.controller_class.load(io.BytesIO(z.read("controller.zip")), device="cpu"))
        return agent


class AEDynaSAC(AEDyna):
    """AE-DYNA-SAC: SAC trained from scratch on every new model, one random member per episode."""

    config_class: ClassVar[type[BaseModel]] = AEDynaSACConfig
    controller_class: ClassVar[type[BaseAlgorithm]] = SAC
    reset_controller = True
    algorithm: ClassVar[str] = "ae-dyna-sac"

    def _new_controller(self, env: ModelVecEnv, seed: int) -> BaseAlgorithm:
        c = self.config
        assert isinstance(c, AEDynaSACConfig)
        action_dims = float(np.prod(env.action_space.shape or (1,)))
        return SAC(
            "MlpPolicy", env, learning_rate=c.learning_rate, buffer_size=max(c.epoch_steps * c.max_epochs, 1000),
            learning_starts=c.learning_starts, batch_size=c.batch_size, tau=c.tau, gamma=c.gamma,
            train_freq=1, gradient_steps=c.gradient_steps, policy_kwargs={"net_arch": list(c.net_arch)},
            ent_coef=c.ent_coef, target_entropy=c.target_entropy_per_dim * action_dims,
            seed=seed, device="cpu", verbose=0,
        )


class METRPO(AEDyna):
    """ME-TRPO: one TRPO policy improved across all refits, a random member per synthetic step."""

    config_class: ClassVar[type[BaseModel]] = METRPOConfig
    controller_class: ClassVar[type[BaseAlgorithm]] = TRPO
    reset_controller = False
    algorithm: ClassVar[str] = "me-trpo"

    def _new_controller(self, env: ModelVecEnv, seed: int) -> BaseAlgorithm:
        c = self.config
        assert isinstance(c, METRPOConfig)
        n_batch = c.n_steps * env.num_envs
        return TRPO(
            "MlpPolicy", env, learning_rate=c.learning_rate, n_steps=c.n_steps, batch_size=min(128, n_batch),
            gamma=c.gamma, target_kl=c.target_kl,
            policy_kwargs={"net_arch": list(c.net_arch), "log_std_init": c.log_std_init},
            seed=seed, device="cpu", verbose=0,
        )

