"""The paper's appendix benchmark: Pendulum-v1 with Gaussian observation noise (recorded, not a gate).

Every `eval_every` training steps, 10 test episodes of the deterministic policy (noisy
observations too, other seeds than training); the result is the first training step count at
which their mean return exceeds -200 (paper: ~10 000 steps for NAF2 with noise 0.05).
The FERMI-tuned NAF defaults (gamma 0.9, reward_power 0.5, 10 updates per step) fit a
10-step task; Pendulum's 200-step episodes get the usual continuous-control settings
(`PENDULUM_DEFAULTS`, per algorithm), each overridable with `params`.
"""

from __future__ import annotations

import time
from typing import Any

import gymnasium as gym
import numpy as np
import torch

from agents.base import Policy, Progress
from agents.registry import make_agent

SOLVED_RETURN = -200.0
TEST_SEED = 50_000  # test episodes: seeds TEST_SEED + k, never used for training
NAF_PENDULUM: dict[str, Any] = {
    "gamma": 0.99,
    "reward_power": 1.0,
    "reward_scale": 0.1,  # Pendulum's rewards are in [-16, 0]
    "gradient_steps": 5,  # 1 did not swing up within 20 000 steps (seed 0, best -844); 5: 4000 and 8000
    "warmup_steps": 1000,
    "noise_sigma": 0.3,
    "noise_final": 0.3,
    "mu_scale": 1.0,
    "aim_above": None,  # NAF2's final approach fits a ridge to -(1 - I) rewards: no ridge on a pendulum
}
# AE-DYNA: Pendulum's reward depends on the state before the step and on the torque, so the
# reward is learnt jointly from (s, a); one real episode (200 steps) before the first fit and
# between refits; synthetic rollouts of 20 steps from real states, bootstrapped by the critic.
AE_DYNA_PENDULUM: dict[str, Any] = {
    "initial_steps": 200,
    "batch_steps": 200,
    "horizon": 20,
    "terminate_above": None,
    "gamma": 0.99,
    "ensemble": {"model": "ensemble", "reward_input": "joint", "hidden_units": 32},  # no ridge on a pendulum
}
PENDULUM_DEFAULTS: dict[str, dict[str, Any]] = {
    "naf": NAF_PENDULUM, "naf2": NAF_PENDULUM, "ae-dyna-sac": AE_DYNA_PENDULUM, "me-trpo": AE_DYNA_PENDULUM,
}


def pendulum_params(algo: str, params: dict[str, Any] | None) -> dict[str, Any]:
    """The algorithm's Pendulum settings with the caller's overrides on top."""
    if algo not in PENDULUM_DEFAULTS:
        raise ValueError(f"no Pendulum settings for '{algo}'; known: {', '.join(PENDULUM_DEFAULTS)}")
    return PENDULUM_DEFAULTS[algo] | (params or {})


class ObservationNoise(gym.ObservationWrapper[Any, Any, Any]):
    """Adds N(0, sigma^2) to every observation (seeded by reset(seed=...))."""

    def __init__(self, env: gym.Env[Any, Any], sigma: float, seed: int) -> None:
        super().__init__(env)
        self.sigma = sigma
        self.rng = np.random.default_rng(seed)

    def observation(self, observation: Any) -> Any:
        if self.sigma == 0:
            return observation
        noisy = observation + self.sigma * self.rng.standard_normal(np.shape(observation))
        return noisy.astype(np.float32)


def make_pendulum(obs_noise: float, seed: int) -> gym.Env[Any, Any]:
    env = ObservationNoise(gym.make("Pendulum-v1"), obs_noise, seed)
    env.reset(seed=seed)
    env.action_space.seed(seed)
    return env


def test_return(policy: Any, env: gym.Env[Any, Any], episodes: int = 10, seed: int = TEST_SEED) -> float:
    returns = []
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        total, done = 0.0, False
        while not done:
            action, _ = policy.predict(obs, deterministic=True)
            obs, reward, terminated, truncated, _ = env.step(action)
            total += float(reward)
            done = terminated or truncated
        returns.append(total)
    return float(np.mean(returns))


def run_seed(
    algo: str, seed: int, budget: int, obs_noise: float, eval_every: int, params: dict[str, Any] | None = None,
) -> dict[str, Any]:
    agent = make_agent(algo, pendulum_params(algo, params), seed=seed)
    train_env = make_pendulum(obs_noise, seed)
    test_env = make_pendulum(obs_noise, seed + 1_000)
    curve: list[list[float]] = []
    solved: list[int] = []
    eval_s = 0.0

    def callback(agent: Policy, progress: Progress) -> bool:
        nonlocal eval_s
        if progress.steps % eval_every == 0:
            tick = time.perf_counter()
            mean = test_return(agent, test_env)
            eval_s += time.perf_counter() - tick
            curve.append([progress.steps, mean])
            if mean > SOLVED_RETURN and not solved:
                solved.append(progress.steps)
                return False
        return True

    start = time.perf_counter()
    agent.learn(train_env, budget, callback)
    return {
        "seed": seed,
        "steps_to_solve": solved[0] if solved else None,
        "best_test_return": max((c[1] for c in curve), default=None),
        "train_wall_s": time.perf_counter() - start - eval_s,
        "learning_curve": curve,
    }


def run_pendulum_benchmark(
    algo: str = "naf2", seeds: list[int] | None = None, budget: int = 20_000, obs_noise: float = 0.05,
    eval_every: int = 500, params: dict[str, Any] | None = None, threads: int = 1,
) -> dict[str, Any]:
    torch.set_num_threads(threads)
    pendulum_params(algo, params)  # an unknown algorithm fails before any training
    seeds = seeds if seeds is not None else [0]
    runs = [run_seed(algo, seed, budget, obs_noise, eval_every, params) for seed in seeds]
    solved = [r["steps_to_solve"] for r in runs if r["steps_to_solve"] is not None]
    return {
        "benchmark": "pendulum-v1", "algo": algo, "obs_noise": obs_noise, "budget": budget,
        "eval_every": eval_every, "solved_return": SOLVED_RETURN, "seeds": seeds,
        "params": pendulum_params(algo, params),
        "median_steps_to_solve": float(np.median(solved)) if len(solved) * 2 > len(seeds) else None,
        "solved_fraction": len(solved) / len(seeds), "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(), "per_seed": runs,
    }
