"""The verification protocol, used everywhere (benchmarks, service, demo).

- Every `eval_every` real training steps, run `n_episodes` episodes of the deterministic
  policy from seeded random starts (max 10 steps) on a separate env; these steps are
  neither counted as training data nor learned from.
- `steps_to_solve` is the number of real training steps when a verification first
  reaches 100 % success; training may stop there. That decision uses the *measured*
  success (`solve_on="measured"`), the only one a real machine can see. An episode's
  measured success is the env's termination, i.e. a success *confirmed* by the machine's
  success rule (machine_interface.success: repeated readings at the same setting until a
  confidence bound clears the threshold), never a single reading above it; the
  confirmation readings do not count as episode steps. Noise-free, one exact reading
  decides and measured and true success are the same.
- The final check (and `success_rate` everywhere) is judged on the true (noise-free)
  intensity when the machine knows it (simulators), otherwise on the measured one; both
  are reported.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np

from agents.base import Callback, Policy, Progress, follow_command

VERIFY_SEED = 10_000  # starts of the periodic verifications
FINAL_SEED = 20_000  # starts of the final check: other seeds than any verification


@dataclass
class EpisodeResult:
    length: int  # steps taken; 0 when the start already met the threshold
    success: bool  # judged on the true intensity when known
    measured_success: bool
    initial_intensity: float
    final_intensity: float
    intensities: list[float] = field(default_factory=list)
    # Machine time of the episode as a correction would spend it: actuator writes after the start
    # (the reset's ramp is the protocol's, not the policy's) and objective readings from the start's
    # own reading on, confirmations included. None when the env is not a machine's.
    writes: int | None = None
    readings: int | None = None


@dataclass
class EvaluationResult:
    success_rate: float
    measured_success_rate: float
    mean_episode_length: float
    std_episode_length: float
    episodes: list[EpisodeResult]

    @property
    def machine_time(self) -> list[int]:
        """Writes + readings of each episode (empty when the env does not count them)."""
        return [e.writes + e.readings for e in self.episodes if e.writes is not None and e.readings is not None]

    def failure_kinds(self, threshold: float) -> dict[str, int]:
        """Why the episodes without a confirmed success failed, from their readings (the start's included):
        `dark` never read a tenth of the threshold (no light found), `below` found light but no reading
        crossed the threshold, `unconfirmed` crossed it and the success rule did not confirm it."""
        kinds = {"dark": 0, "below": 0, "unconfirmed": 0}
        for episode in self.episodes:
            if episode.measured_success:
                continue
            top = max(episode.intensities, default=0.0)
            kinds["dark" if top < 0.1 * threshold else "below" if top <= threshold else "unconfirmed"] += 1
        return kinds

    def summary(self) -> dict[str, float]:
        out = {
            "success_rate": self.success_rate,
            "measured_success_rate": self.measured_success_rate,
            "mean_episode_length": self.mean_episode_length,
            "std_episode_length": self.std_episode_length,
        }
        if self.machine_time:
            out["median_machine_time"] = float(np.median(self.machine_time))
        return out


def random_starts(n: int, seed: int, dim: int = 4) -> np.ndarray:
    """Seeded uniform starts in [0, 1]^dim: the same for every algorithm of a benchmark."""
    return np.random.default_rng(seed).uniform(0.0, 1.0, size=(n, dim))


def _success(info: dict[str, Any]) -> tuple[bool, bool]:
    measured = bool(info["success"])
    return bool(info.get("true_success", measured)), measured


def run_episode(
    policy: Policy, env: gym.Env[Any, Any], start: Sequence[float] | None = None, max_steps: int = 10
) -> EpisodeResult:
    options = {"state": list(map(float, start))} if start is not None else None
    obs, info = env.reset(options=options)
    machine: Any = getattr(env.unwrapped, "machine", None)  # the SafeMachine of a MachineEnv counts both
    counted = hasattr(machine, "writes") and hasattr(machine, "readings")
    writes0 = machine.writes if counted else 0
    readings0 = machine.readings - int(info.get("readings", 1)) if counted else 0
    intensities = [float(info["intensity"])]
    success, measured = _success(info)
    steps = 0
    # a recurrent policy's state (the tracked command), started from the command the reset sent (its
    # read-back may be stale) and passed back each step
    state: Any = follow_command(policy, None, info)
    start_unknown = state is None
    while not measured and steps < max_steps:
        first = np.array([steps == 0 and start_unknown])
        action, state = policy.predict(obs, state=state, episode_start=first, deterministic=True)
        obs, _, terminated, truncated, info = env.step(action)
        state = follow_command(policy, state, info)
        steps += 1
        intensities.append(float(info["intensity"]))
        success, measured = _success(info)
        if terminated or truncated:
            break
    return EpisodeResult(steps, success, measured, intensities[0], intensities[-1], intensities,
                         writes=machine.writes - writes0 if counted else None,
                         readings=machine.readings - readings0 if counted else None)


def evaluate(
    policy: Policy, env: gym.Env[Any, Any], n_episodes: int = 50, seed: int = VERIFY_SEED, max_steps: int = 10,
    stop_after_failures: int | None = None,
) -> EvaluationResult:
    """`stop_after_failures`: end after that many episodes without a confirmed success (the verdict is
    known by then and the rest would only cost machine time); the episodes run are the first ones of
    the full protocol (the starts do not depend on `n_episodes`)."""
    dim = int(np.prod(env.observation_space.shape or (4,)))
    episodes: list[EpisodeResult] = []
    failures = 0
    for start in random_starts(n_episodes, seed, dim):
        episodes.append(run_episode(policy, env, start, max_steps))
        failures += not episodes[-1].measured_success
        if stop_after_failures is not None and failures >= stop_after_failures:
            break
    lengths = np.array([e.length for e in episodes], dtype=float)
    return EvaluationResult(
        success_rate=float(np.mean([e.success for e in episodes])),
        measured_success_rate=float(np.mean([e.measured_success for e in episodes])),
        mean_episode_length=float(lengths.mean()),
        std_episode_length=float(lengths.std()),
        episodes=episodes,
    )


class VerificationCallback:
    """Runs the verification protocol during `learn`; records the curve and `steps_to_solve`."""

    def __init__(
        self,
        eval_env: gym.Env[Any, Any],
        eval_every: int = 50,
        n_episodes: int = 50,
        seed: int = VERIFY_SEED,
        stop_when_solved: bool = True,
        then: Callback | None = None,
        solve_on: Literal["measured", "true"] = "measured",
    ) -> None:
        if eval_every < 1 or n_episodes < 1:
            raise ValueError("eval_every and n_episodes must be >= 1")
        if solve_on not in ("measured", "true"):
            raise ValueError("solve_on must be 'measured' or 'true'")
        self.solve_on = solve_on
        self.eval_env = eval_env
        self.eval_every = eval_every
        self.n_episodes = n_episodes
        self.seed = seed
        self.stop_when_solved = stop_when_solved
        self.then = then
        # (steps, success_rate, mean_episode_length, measured_success_rate)
        self.curve: list[tuple[int, float, float, float]] = []
        self.steps_to_solve: int | None = None
        self.last: EvaluationResult | None = None

    def __call__(self, agent: Policy, progress: Progress) -> bool:
        keep_going = True
        if progress.steps % self.eval_every == 0:
            result = evaluate(agent, self.eval_env, self.n_episodes, self.seed)
            self.last = result
            self.curve.append(
                (progress.steps, result.success_rate, result.mean_episode_length, result.measured_success_rate)
            )
            progress.metrics["verify_success_rate"] = result.success_rate
            progress.metrics["verify_measured_success_rate"] = result.measured_success_rate
            progress.metrics["verify_mean_episode_length"] = result.mean_episode_length
            solved = result.measured_success_rate if self.solve_on == "measured" else result.success_rate
            if solved >= 1.0 and self.steps_to_solve is None:
                self.steps_to_solve = progress.steps
                keep_going = not self.stop_when_solved
        if self.then is not None and not self.then(agent, progress):
            keep_going = False
        return keep_going

    def report(self) -> dict[str, Any]:
        return {
            "steps_to_solve": self.steps_to_solve,
            "learning_curve": [list(point) for point in self.curve],
            "last_verification": asdict(self.last) if self.last else None,
        }
