"""Sample-efficiency benchmark: real steps to a 100 % verification, on the simulated FERMI.

Every algorithm runs under exactly the same protocol (agents/evaluation.py):
- a training env (uniformly random starts, max 10 steps) and a separate verification env;
- every `eval_every` real training steps, 50 verification episodes of the deterministic policy
  from seeded starts (VERIFY_SEED); `steps_to_solve` is the training step count of the first
  verification at 100 % success, where training stops;
- the returned policy is checked on 100 fresh episodes (FINAL_SEED), success judged on the true
  (noise-free) intensity, with the measured success reported beside it.

Algorithms: every name of `agents.registry.ALGORITHMS` (built by `make_agent`), `sb3-td3` and
`sb3-sac` (Stable-Baselines3, driven through a callback adaptor so they see the same protocol) and
`oracle` (no training: on the simulator the time-optimal oracle, the yardstick of episode length;
on the twin straight steps to the fitted peak, the yardstick of what confirming costs with perfect aim).

`train_wall_s` is the wall time of `learn` minus the time spent in verifications (those are the
protocol's cost, not the algorithm's). Everything is seeded: the same command line gives the same
figures except wall times. Reproduce: `beamtune bench sample-efficiency --algo naf2 --json PATH`.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from agents.base import Policy, Progress
from agents.evaluation import FINAL_SEED, VERIFY_SEED, VerificationCallback, evaluate
from agents.oracles import TimeOptimalOracle, TwinPeakOracle
from agents.registry import ALGORITHMS, make_agent
from machine_interface.config import (
    DEFAULT_MACHINE,
    TWIN_MACHINE,
    FermiSimConfig,
    FermiTwinConfig,
    default_machines,
    make_env,
)
from machine_interface.env import MachineEnv
from machine_interface.fermi_sim import FermiSimOptions

SB3_ALGOS = ("sb3-td3", "sb3-sac")
EXTRA_ALGOS = (*SB3_ALGOS, "oracle")
VERIFY_EPISODES = 50
EPISODE_STEPS = 10  # the protocol's episode length (the built-in entries' too)
FINAL_EPISODES = 100
# Offsets of the simulator seeds, so that training, verification and final-check noise never share a stream.
_VERIFY_ENV_SEED = 1_000
_FINAL_ENV_SEED = 2_000


def known_algorithms() -> list[str]:
    return sorted(ALGORITHMS) + list(EXTRA_ALGOS)


ENVS = ("sim", "twin")


def machine_config(noise: float, lag: float, seed: int, env_name: str = "sim") -> FermiSimConfig | FermiTwinConfig:
    """The built-in machine entry (`fermi-sim` or `fermi-2020-twin`, as `make_env` opens it for the
    service), with only the simulator's noise, lag and seed set: the same safety and success settings."""
    built_in = default_machines()
    if env_name == "twin":
        twin = built_in[TWIN_MACHINE]
        assert isinstance(twin, FermiTwinConfig)
        return twin.model_copy(update={"twin": twin.twin.model_copy(update={"seed": seed})})
    if env_name == "sim":
        sim = built_in[DEFAULT_MACHINE]
        assert isinstance(sim, FermiSimConfig)
        return sim.model_copy(update={"sim": FermiSimOptions(noise=noise, lag=lag, seed=seed)})
    raise ValueError(f"unknown env '{env_name}'; choose one of {', '.join(ENVS)}")


def make_sim_env(noise: float, lag: float, seed: int, env_name: str = "sim") -> MachineEnv:
    """The simulated FERMI with intensity noise `noise` (relative) and read-back lag `lag`, 10-step episodes.

    `env_name="twin"`: the FERMI twin fitted to the July 2020 data (`beamtune/FermiSeedLaserTwin-v0`),
    with its measured noise, bursty lag and frozen readings; `noise` and `lag` do not apply to it.
    """
    env = make_env(machine_config(noise, lag, seed, env_name), max_episode_steps=EPISODE_STEPS)
    env.reset(seed=seed)  # seeds the random starts as well as the simulator's noise
    env.action_space.seed(seed)
    return env


class _Recorder:
    """Wraps the verification callback: remembers the step count and the time verifications took."""

    def __init__(self, verify: VerificationCallback) -> None:
        self.verify = verify
        self.verify_s = 0.0
        self.steps = 0
        self.episodes = 0

    def __call__(self, agent: Policy, progress: Progress) -> bool:
        self.steps = progress.steps
        self.episodes = progress.episodes
        start = time.perf_counter()
        keep_going = self.verify(agent, progress)
        self.verify_s += time.perf_counter() - start
        return keep_going


# -- Stable-Baselines3 ----------------------------------------------------------------------------
def _sb3_model(algo: str, env: MachineEnv, seed: int, budget: int) -> Any:
    """TD3/SAC with settings for this short-horizon task: [64, 64], lr 1e-3, one update per step.

    gamma 0.9: episodes last at most 10 steps, so a long horizon only slows the value fit.
    TD3 explores with Gaussian noise of 0.3 of the half action range (constant, as the issue's
    prototype found best for this task); SAC uses its automatic entropy tuning.
    """
    from stable_baselines3 import SAC, TD3
    from stable_baselines3.common.noise import NormalActionNoise

    common: dict[str, Any] = {
        "learning_rate": 1e-3,
        "buffer_size": max(budget, 1),
        "learning_starts": 100,
        "batch_size": 64,
        "gamma": 0.9,
        "train_freq": 1,
        "gradient_steps": 1,
        "policy_kwargs": {"net_arch": [64, 64]},
        "seed": seed,
        "device": "cpu",
        "verbose": 0,
    }
    if algo == "sb3-td3":
        half = np.asarray(env.max_action, dtype=np.float64)
        noise = NormalActionNoise(mean=np.zeros_like(half), sigma=0.3 * half)
        return TD3("MlpPolicy", env, action_noise=noise, **common)
    return SAC("MlpPolicy", env, **common)


def _sb3_adaptor(callback: _Recorder, budget: int) -> Any:
    """An SB3 BaseCallback that calls our callback after every real step (False stops `learn`)."""
    from stable_baselines3.common.callbacks import BaseCallback

    class ProtocolCallback(BaseCallback):
        def __init__(self) -> None:
            super().__init__()
            self.episodes = 0

        def _on_step(self) -> bool:
            dones = self.locals.get("dones")
            if dones is not None:
                self.episodes += int(np.sum(dones))
            rewards = self.locals.get("rewards")
            infos = self.locals.get("infos") or [{}]
            progress = Progress(
                steps=int(self.num_timesteps),
                budget=budget,
                episodes=self.episodes,
                last_reward=float(rewards[0]) if rewards is not None else 0.0,
                last_info=dict(infos[0]),
            )
            return bool(callback(self.model, progress))

    return ProtocolCallback()


# -- one seed -------------------------------------------------------------------------------------
@dataclass
class SeedResult:
    seed: int
    steps_to_solve: int | None
    steps_used: int
    final_success_rate: float
    final_measured_success_rate: float
    final_mean_episode_length: float
    final_std_episode_length: float
    train_wall_s: float
    verify_wall_s: float
    learning_curve: list[list[float]]
    # Machine time (safety-layer counters): training, every verification (their reset ramps
    # included) and the final check's median per episode (from the start's reading on).
    train_writes: int = 0
    train_readings: int = 0
    verify_writes: int = 0
    verify_readings: int = 0
    final_median_machine_time: float | None = None
    compute_s_per_real_step: float | None = None
    # the final check's episodes without a confirmed success, by why (EvaluationResult.failure_kinds)
    final_failures: dict[str, int] = field(default_factory=dict)
    extra: dict[str, Any] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        out = {k: v for k, v in self.__dict__.items() if k != "extra"}
        if out["compute_s_per_real_step"] is None:
            del out["compute_s_per_real_step"]
        out.update(self.extra)
        return out


def run_seed(
    algo: str,
    seed: int,
    budget: int,
    noise: float = 0.0,
    lag: float = 0.0,
    eval_every: int = 50,
    params: dict[str, Any] | None = None,
    env_name: str = "sim",
) -> SeedResult:
    """Train one seed of `algo` under the verification protocol and run the final check."""
    np.random.seed(seed)
    torch.manual_seed(seed)
    train_env = make_sim_env(noise, lag, seed, env_name)
    eval_env = make_sim_env(noise, lag, seed + _VERIFY_ENV_SEED, env_name)
    final_env = make_sim_env(noise, lag, seed + _FINAL_ENV_SEED, env_name)
    verify = VerificationCallback(eval_env, eval_every=eval_every, n_episodes=VERIFY_EPISODES, seed=VERIFY_SEED)
    recorder = _Recorder(verify)
    policy: Policy
    compute_s: float | None = None
    start = time.perf_counter()
    if algo == "oracle":
        oracle = TwinPeakOracle if env_name == "twin" else TimeOptimalOracle
        policy = oracle(eval_env)
        recorder(policy, Progress(steps=0, budget=budget, episodes=0, last_reward=0.0))
        policy = oracle(final_env)
    elif algo in SB3_ALGOS:
        model = _sb3_model(algo, train_env, seed, budget)
        model.learn(total_timesteps=budget, callback=_sb3_adaptor(recorder, budget))
        policy = model
    elif algo in ALGORITHMS:
        agent = make_agent(algo, params, seed=seed)
        agent.learn(train_env, budget, recorder)
        policy = agent
        raw = getattr(agent, "compute_seconds", None)
        if isinstance(raw, float) and recorder.steps > 0:
            compute_s = raw / recorder.steps
    else:
        raise ValueError(f"unknown algorithm '{algo}'; known: {', '.join(known_algorithms())}")
    total = time.perf_counter() - start
    final = evaluate(policy, final_env, FINAL_EPISODES, FINAL_SEED)
    return SeedResult(
        seed=seed,
        steps_to_solve=verify.steps_to_solve,
        steps_used=recorder.steps,
        final_success_rate=final.success_rate,
        final_measured_success_rate=final.measured_success_rate,
        final_mean_episode_length=final.mean_episode_length,
        final_std_episode_length=final.std_episode_length,
        train_wall_s=round(total - recorder.verify_s, 3),
        verify_wall_s=round(recorder.verify_s, 3),
        learning_curve=[list(point) for point in verify.curve],
        train_writes=train_env.machine.writes,
        train_readings=train_env.machine.readings,
        verify_writes=eval_env.machine.writes,
        verify_readings=eval_env.machine.readings,
        final_median_machine_time=final.summary().get("median_machine_time"),
        compute_s_per_real_step=compute_s,
        final_failures=final.failure_kinds(final_env.threshold),  # the episodes' intensities are relative too
    )


# -- a whole run ----------------------------------------------------------------------------------
def median_steps_to_solve(steps: Sequence[int | None]) -> float | None:
    """Median with unsolved seeds counted as infinitely slow; None unless more than half solved."""
    values = sorted(float("inf") if s is None else float(s) for s in steps)
    if not values:
        return None
    median = statistics.median(values)
    return None if median == float("inf") else median


def _median_or_none(values: Sequence[float | None]) -> float | None:
    known = [v for v in values if v is not None]
    return statistics.median(known) if known else None


def _total(row: dict[str, Any], part: str) -> float | None:
    writes, readings = row.get(f"{part}_writes"), row.get(f"{part}_readings")
    return None if writes is None or readings is None else float(writes + readings)


def seed_aggregates(per_seed: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A run's medians and spread across seeds, from its per-seed rows (also for merged runs)."""
    solved = [r["steps_to_solve"] for r in per_seed]
    solved_steps = [s for s in solved if s is not None]
    finals = [r["final_success_rate"] for r in per_seed]
    return {
        "median_steps_to_solve": median_steps_to_solve(solved),
        # spread across seeds: the max is None unless every seed solved (an unsolved one is above any budget)
        "min_steps_to_solve": min(solved_steps) if solved_steps else None,
        "max_steps_to_solve": max(solved_steps) if len(solved_steps) == len(solved) else None,
        "solved_fraction": len(solved_steps) / len(solved),
        "median_final_success_rate": statistics.median(finals),
        "min_final_success_rate": min(finals),
        "max_final_success_rate": max(finals),
        "median_final_measured_success_rate": statistics.median(r["final_measured_success_rate"] for r in per_seed),
        "median_final_mean_episode_length": statistics.median(r["final_mean_episode_length"] for r in per_seed),
        "median_train_wall_s": statistics.median(r["train_wall_s"] for r in per_seed),
        # machine time: rows recorded before the bench counted it have none
        # (benchmarks/decisions/014-confirmation-per-episode-and-tracking.md)
        "median_train_machine_time": _median_or_none([_total(r, "train") for r in per_seed]),
        "median_verify_machine_time": _median_or_none([_total(r, "verify") for r in per_seed]),
        "median_final_machine_time": _median_or_none([r.get("final_median_machine_time") for r in per_seed]),
        "median_compute_s_per_real_step": _median_or_none([r.get("compute_s_per_real_step") for r in per_seed]),
    }


def oracle_mean_episode_length(noise: float, lag: float) -> float:
    """The time-optimal oracle on the final-check starts: the floor the agents are measured against."""
    env = make_sim_env(noise, lag, _FINAL_ENV_SEED)
    return evaluate(TimeOptimalOracle(env), env, FINAL_EPISODES, FINAL_SEED).mean_episode_length


def run_benchmark(
    algo: str,
    seeds: Sequence[int],
    budget: int,
    noise: float = 0.0,
    lag: float = 0.0,
    eval_every: int = 50,
    params: dict[str, Any] | None = None,
    threads: int = 2,
    on_seed: Callable[[str, SeedResult], None] | None = None,
    env_name: str = "sim",
) -> dict[str, Any]:
    """All seeds of one algorithm; returns the JSON document of the issue's contract."""
    if budget < 1 or eval_every < 1:
        raise ValueError("budget and eval-every must be >= 1")
    if not seeds:
        raise ValueError("give at least one seed")
    if env_name not in ENVS:
        raise ValueError(f"unknown env '{env_name}'; choose one of {', '.join(ENVS)}")
    if algo not in ALGORITHMS and algo not in EXTRA_ALGOS:
        raise ValueError(f"unknown algorithm '{algo}'; known: {', '.join(known_algorithms())}")
    if params and algo not in ALGORITHMS:
        params = None  # parameters are for the registry's agents; SB3 and the oracle have fixed settings
    torch.set_num_threads(threads)
    load_before = os.getloadavg()
    per_seed: list[SeedResult] = []
    for seed in seeds:
        result = run_seed(algo, seed, budget, noise, lag, eval_every, params, env_name)
        per_seed.append(result)
        if on_seed is not None:
            on_seed(algo, result)
    config = machine_config(noise, lag, 0, env_name)  # the rule from the entry itself: no extra env to open
    return {
        "algo": algo,
        "env": env_name,
        "noise": noise,
        "lag": lag,
        "budget": budget,
        "eval_every": eval_every,
        "seeds": list(seeds),
        "params": params or {},
        # the machine's own success rule and episode length (the built-in entry's), as the run used them
        "success_rule": config.success_config().model_dump(mode="json"),
        "threshold": config.threshold,
        "max_episode_steps": EPISODE_STEPS,
        **seed_aggregates([r.as_dict() for r in per_seed]),
        # the oracles read the simulator's optimum; the twin has no such closed form
        "oracle_mean_episode_length": oracle_mean_episode_length(noise, lag) if env_name == "sim" else None,
        "torch_version": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "python_version": platform.python_version(),
        "load_average_before": list(load_before),
        "load_average_after": list(os.getloadavg()),
        "per_seed": [r.as_dict() for r in per_seed],
    }


def plot_learning_curves(runs: Sequence[dict[str, Any]], path: str | Path) -> None:
    """One PNG for all algorithms of a run: verification success and episode length against real steps."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_success, ax_length) = plt.subplots(1, 2, figsize=(12, 4.5))
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    for i, run in enumerate(runs):
        colour = colours[i % len(colours)]
        for j, seed in enumerate(run["per_seed"]):
            curve = np.asarray([point[:3] for point in seed["learning_curve"]], dtype=float).reshape(-1, 3)
            label = run["algo"] if j == 0 else None
            marker = "o" if len(curve) == 1 else None
            ax_success.plot(curve[:, 0], curve[:, 1], color=colour, alpha=0.7, label=label, marker=marker)
            ax_length.plot(curve[:, 0], curve[:, 2], color=colour, alpha=0.7, label=label, marker=marker)
    if runs:
        if runs[0]["oracle_mean_episode_length"] is not None:  # none on the twin
            ax_length.axhline(runs[0]["oracle_mean_episode_length"], color="k", ls="--", lw=1,
                              label="time-optimal oracle")
        if runs[0].get("env", "sim") == "twin":
            fig.suptitle(f"Sample efficiency on the FERMI twin (July 2020 fit, seeds {runs[0]['seeds']})")
        else:
            title = f"noise {runs[0]['noise']}, lag {runs[0]['lag']}, seeds {runs[0]['seeds']}"
            fig.suptitle(f"Sample efficiency on the simulated FERMI ({title})")
    ax_success.set(xlabel="real training steps", ylabel="verification success rate", ylim=(-0.02, 1.02))
    ax_length.set(xlabel="real training steps", ylabel="mean verification episode length")
    for ax in (ax_success, ax_length):
        ax.grid(alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_json(runs: Sequence[dict[str, Any]], path: str | Path) -> None:
    """One algorithm: its document; several: {"runs": [...]}."""
    document: dict[str, Any] = dict(runs[0]) if len(runs) == 1 else {"runs": list(runs)}
    args = sys.argv[1:]
    document["command"] = " ".join(["beamtune", *args[args.index("bench") :]]) if "bench" in args else None
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(document, indent=2) + "\n")
