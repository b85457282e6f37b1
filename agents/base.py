"""The interface every Beamtune algorithm offers, in the shape Stable-Baselines3 users know.

`learn(env, budget, callback)` trains on any gymnasium env for `budget` real steps;
`predict(obs, deterministic=True)` returns `(action, None)` exactly like SB3, so SB3
models and Beamtune agents are interchangeable in evaluation code; `save()` returns the
whole agent as bytes and `load(bytes)` restores an identical policy.
Agents know nothing of HTTP or SQL.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, field
from typing import Annotated, Any, Protocol, Self, runtime_checkable

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from pydantic import Field

# Bounds the agents' configs share: a value outside them is refused, with the field's name, before a
# run is queued, instead of failing (or exhausting the worker's memory) inside the job.
LayerWidth = Annotated[int, Field(ge=1, le=4096, description="units of a hidden layer")]
MAX_LAYERS = 4
MAX_STEPS = 10_000_000  # the API's largest budget
MAX_BUFFER = 1_000_000  # transitions a replay buffer preallocates


@dataclass
class Progress:
    """What an agent reports after every real environment step."""

    steps: int  # real environment steps used for training so far
    budget: int
    episodes: int  # finished training episodes
    last_reward: float
    last_info: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)  # algorithm-specific (losses, ...)


class Callback(Protocol):
    """Called after every real step; returning False stops training (cancel, solved)."""

    def __call__(self, agent: Policy, progress: Progress) -> bool: ...


class Policy(Protocol):
    """Anything that maps observations to actions the SB3 way (Beamtune agents, SB3 models, oracles)."""

    def predict(
        self,
        observation: NDArray[np.float32],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]: ...


@runtime_checkable
class TracksCommands(Protocol):
    """A policy whose recurrent state holds the command it believes the env sent (NAF's
    `track_commands`). A Beamtune env reports the command it really sent (`info["commanded_state"]`:
    the safety layer may hold a step short while a read-back is stale), and every loop that steps
    such a policy hands it back with `sync_command` (`follow_command` below)."""

    def sync_command(self, state: Any, command: NDArray[np.float64]) -> Any: ...


def follow_command(policy: Policy, state: Any, info: dict[str, Any]) -> Any:
    """The policy's recurrent state after a step, told the command the env really sent."""
    if isinstance(policy, TracksCommands) and "commanded_state" in info:
        return policy.sync_command(state, np.asarray(info["commanded_state"], dtype=np.float64))
    return state


class Agent(ABC):
    """Base class of the trainable algorithms (NAF, NAF2, AE-DYNA-SAC, ME-TRPO)."""

    algorithm: str

    @abstractmethod
    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        """Train online for at most `budget` real steps of `env`."""

    @abstractmethod
    def predict(
        self,
        observation: NDArray[np.float32],
        state: Any = None,
        episode_start: Any = None,
        deterministic: bool = True,
    ) -> tuple[NDArray[np.float32], Any]: ...

    @abstractmethod
    def save(self) -> bytes: ...

    @classmethod
    @abstractmethod
    def load(cls, data: bytes) -> Self: ...
