"""The synthetic environment: many short episodes at once on the anchored ensemble.

An SB3 `VecEnv`, so SAC and TRPO train on it unchanged. It keeps the real env's rules:
the same action limits (actions clipped to the action space), the same state bounds,
the same reward (the model's prediction of -(1 - I/I_ref)) and termination (reward
above `terminate_above`, i.e. I/I_ref > 0.95 at FERMI), and a short horizon (the paper
used <= 10 steps) to keep compounding model errors small. Episodes start from states of
the real data.

Uncertainty handling (paper §III.C, "Handling of the model uncertainty"):
- "episode": one random member for a whole synthetic episode (AE-DYNA-SAC),
- "step": a random member at every step (ME-TRPO, as in Kurutach et al. 2018),
- "sample": next state and reward drawn from N(mean, std) over the members,
- "pessimistic": the member that predicts the lowest reward.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from stable_baselines3.common.vec_env import VecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvIndices, VecEnvObs, VecEnvStepReturn

from agents.base import Policy
from agents.dynamics import AnchoredEnsemble, FloatArray

UncertaintyMode = Literal["episode", "step", "sample", "pessimistic"]


class ModelVecEnv(VecEnv):
    """`num_envs` synthetic episodes stepped together through one batched ensemble call."""

    def __init__(
        self,
        model: AnchoredEnsemble,
        starts: FloatArray,
        observation_space: gym.spaces.Box,
        action_space: gym.spaces.Box,
        num_envs: int = 16,
        horizon: int = 10,
        terminate_above: float | None = -0.05,
        uncertainty: UncertaintyMode = "episode",
        seed: int | None = None,
    ) -> None:
        if horizon < 1:
            raise ValueError("horizon must be >= 1")
        # The controller acts in [-1, 1] (what SAC's squashing and TRPO's unit-std Gaussian expect);
        # the env rescales to the real action limits.
        self.real_action_space = action_space
        unit = gym.spaces.Box(-1.0, 1.0, shape=action_space.shape, dtype=np.float32)
        self.render_mode = None  # nothing to render; SB3 asks via get_attr
        super().__init__(num_envs, observation_space, unit)
        self.model = model
        self.horizon = horizon
        self.terminate_above = terminate_above
        self.uncertainty = uncertainty
        self.rng = np.random.default_rng(seed)
        self.set_starts(starts)
        self.low = np.asarray(observation_space.low, dtype=np.float64)
        self.high = np.asarray(observation_space.high, dtype=np.float64)
        self.state = np.zeros((num_envs, model.obs_dim))
        self.member = np.zeros(num_envs, dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self._actions = np.zeros((num_envs, model.action_dim))

    def set_starts(self, starts: FloatArray) -> None:
        """Start states for new synthetic episodes (states seen on the real machine)."""
        starts = np.asarray(starts, dtype=np.float64).reshape(-1, self.model.obs_dim)
        if len(starts) == 0:
            raise ValueError("the synthetic env needs at least one start state")
        self.starts = starts

    # -- VecEnv API --------------------------------------------------------------------------
    def _reset_envs(self, which: np.ndarray) -> None:
        k = int(which.sum())
        if k:
            self.state[which] = self.starts[self.rng.integers(len(self.starts), size=k)]
            self.member[which] = self.rng.integers(self.model.config.n_members, size=k)
            self.t[which] = 0

    def reset(self) -> VecEnvObs:
        self._reset_envs(np.ones(self.num_envs, dtype=bool))
        return self.state.astype(np.float32)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)

    def step_wait(self) -> VecEnvStepReturn:
        actions = unit_to_action(self._actions, self.real_action_space)
        next_obs, rewards = transition(self.model, self.state, actions, self.member, self.uncertainty, self.rng)
        next_obs = np.clip(next_obs, self.low, self.high)
        self.t += 1
        never = np.zeros(self.num_envs, dtype=bool)
        terminated = rewards > self.terminate_above if self.terminate_above is not None else never
        truncated = (self.t >= self.horizon) & ~terminated
        done = terminated | truncated
        infos: list[dict[str, Any]] = [{} for _ in range(self.num_envs)]
        for i in np.flatnonzero(done):
            infos[i]["terminal_observation"] = next_obs[i].astype(np.float32)
            infos[i]["TimeLimit.truncated"] = bool(truncated[i])
        self.state = next_obs
        self._reset_envs(done)
        return self.state.astype(np.float32), rewards.astype(np.float32), done, infos

    def close(self) -> None:
        """Nothing to release."""

    def get_attr(self, attr_name: str, indices: VecEnvIndices = None) -> list[Any]:
        return [getattr(self, attr_name) for _ in self._get_indices(indices)]

    def set_attr(self, attr_name: str, value: Any, indices: VecEnvIndices = None) -> None:
        setattr(self, attr_name, value)

    def env_method(self, method_name: str, *method_args: Any, indices: VecEnvIndices = None,
                   **method_kwargs: Any) -> list[Any]:
        return [getattr(self, method_name)(*method_args, **method_kwargs) for _ in self._get_indices(indices)]

    def env_is_wrapped(self, wrapper_class: type[gym.Wrapper[Any, Any, Any, Any]],
                       indices: VecEnvIndices = None) -> list[bool]:
        return [False for _ in self._get_indices(indices)]

    def seed(self, seed: int | None = None) -> Sequence[int | None]:
        self.rng = np.random.default_rng(seed)
        return [seed] * self.num_envs



def unit_to_action(unit: np.ndarray, space: gym.spaces.Box) -> FloatArray:
    """Map controller actions in [-1, 1] onto the real limits (clipping first, as the real env does)."""
    u = np.clip(np.asarray(unit, dtype=np.float64), -1.0, 1.0)
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    return low + (u + 1.0) * 0.5 * (high - low)


def action_to_unit(action: np.ndarray, space: gym.spaces.Box) -> FloatArray:
    low, high = np.asarray(space.low, dtype=np.float64), np.asarray(space.high, dtype=np.float64)
    return np.clip(2.0 * (np.asarray(action, dtype=np.float64) - low) / (high - low) - 1.0, -1.0, 1.0)


def transition(
    model: AnchoredEnsemble,
    state: FloatArray,
    actions: FloatArray,
    member: np.ndarray,
    mode: UncertaintyMode,
    rng: np.random.Generator,
) -> tuple[FloatArray, FloatArray]:
    """One synthetic step for a batch, resolving the ensemble's disagreement by `mode`."""
    pred = model.predict(state, actions)
    rows = np.arange(len(state))
    if mode == "episode":
        chosen = member
    elif mode == "step":
        chosen = rng.integers(model.config.n_members, size=len(state))
    elif mode == "pessimistic":
        chosen = np.argmin(pred.rewards, axis=0)
    elif mode == "sample":
        next_obs = rng.normal(pred.next_obs_mean, pred.next_obs_std)
        rewards = rng.normal(pred.reward_mean, pred.reward_std)
        return next_obs, rewards
    else:
        raise ValueError(f"unknown uncertainty mode {mode!r}")
    return pred.next_obs[chosen, rows], pred.rewards[chosen, rows]


def evaluate_on_members(
    policy: Policy,
    model: AnchoredEnsemble,
    starts: FloatArray,
    action_space: gym.spaces.Box,
    horizon: int = 10,
    terminate_above: float | None = -0.05,
) -> FloatArray:
    """Mean return of the deterministic policy on each member separately, from the same starts.

    This is the paper's controller validation: all members x starts run as one batch.
    `policy` acts in real action units; `action_space` holds the real limits.
    """
    m = model.config.n_members
    k = len(starts)
    state = np.tile(np.asarray(starts, dtype=np.float64), (m, 1))
    member = np.repeat(np.arange(m), k)
    returns = np.zeros(m * k)
    alive = np.ones(m * k, dtype=bool)
    rng = np.random.default_rng(0)
    for _ in range(horizon):
        raw, _ = policy.predict(state.astype(np.float32), deterministic=True)
        low, high = np.asarray(action_space.low, np.float64), np.asarray(action_space.high, np.float64)
        actions = np.clip(np.asarray(raw, dtype=np.float64).reshape(m * k, -1), low, high)
        next_obs, rewards = transition(model, state, actions, member, "episode", rng)
        returns += np.where(alive, rewards, 0.0)
        if terminate_above is not None:
            alive &= ~(rewards > terminate_above)
        state = np.where(alive[:, None], next_obs, state)
        if not alive.any():
            break
    return returns.reshape(m, k).mean(axis=1)
