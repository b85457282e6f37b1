"""The interface every Beamtune algorithm offers, in the shape Stable-Baselines3 users know.

One base class, like SB3's `BaseAlgorithm`, so that the service, the CLI and the benchmarks
drive every algorithm the same way and never probe for methods:
- `Agent(config, seed)`: built from a typed pydantic config (`config_class`, the paper's defaults);
- `setup(observation_space, action_space)`: builds the networks once (`learn` does it itself; call
  it before `add_transitions` / `learn_offline` when no env is at hand);
- `learn(env, budget, callback)`: online, for at most `budget` real steps of `env`;
- `learn_offline(data, budget, callback)`: on stored transitions only, for `budget` updates (the
  algorithm's own unit: NAF's gradient steps, AE-DYNA's synthetic controller steps); no env at all;
- `add_transitions(data)`: recorded transitions into the agent's data (a resumed run's tail, a
  machine's store), learned from by the next `learn` / `learn_offline`;
- `predict(obs, deterministic=True)` returns `(action, state)` exactly like SB3, so SB3 models and
  Beamtune agents are interchangeable in evaluation code;
- `save() -> bytes` / `load(bytes)` restore an identical agent (tensors and plain data only);
- compute accounting: `steps` (real steps learned from), `updates` and `compute_seconds` (the wall
  time an algorithm spends thinking, the cost the paper names as model-based RL's weakness).
Agents know nothing of HTTP or SQL.
"""

from __future__ import annotations

import contextlib
import itertools
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, ClassVar, Generic, Protocol, Self, TypeVar, cast, runtime_checkable

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo
from pydantic_core import InitErrorDetails, PydanticCustomError, ValidationError

from agents.data import Transitions, commanded_setting

# Bounds the agents' configs share: a value outside them is refused, with the field's name, before a
# run is queued, instead of failing (or exhausting the worker's memory) inside the job.
LayerWidth = Annotated[int, Field(ge=1, le=4096, description="units of a hidden layer")]
MAX_LAYERS = 4
MAX_STEPS = 10_000_000  # the API's largest budget
MAX_BUFFER = 1_000_000  # transitions a replay buffer preallocates

# The most memory one agent's config may ask for: its largest arrays, networks and buffers together, as the
# config's `memory_estimate` counts them. A constant, not a service setting: the API that accepts a run, the
# worker that builds its agent and every later load of its policy must agree, and a setting read by only some
# of those processes would let the API accept what a worker then refuses. 2 GiB is 245-790 times what the
# defaults need and leaves a worker host room for several jobs.
MAX_AGENT_BYTES = 2 * 1024**3
# The width (observation = action dimensions) a config is sized for: the caller's machine when it says
# (validation context {"actuators": n}), never less than FERMI's seed laser, so that a worker re-validating
# without a context never refuses what the API accepted for a narrower machine.
ESTIMATE_ACTUATORS = 4
FLOAT_BYTES = 4  # every estimated array is float32 (torch's and SB3's default)


def actuators_of(info: ValidationInfo | None) -> int:
    """The width to size a config for (ESTIMATE_ACTUATORS at least)."""
    context = info.context if info is not None else None
    given = context.get("actuators") if isinstance(context, dict) else None
    return max(int(given), ESTIMATE_ACTUATORS) if isinstance(given, int) else ESTIMATE_ACTUATORS


def refused(title: str, loc: tuple[str, ...], message: str, value: Any) -> ValidationError:
    """A cross-field refusal raised from a config's after-validator with `loc` its field (pydantic prefixes a
    nested config's path), so that the service answers 422 at ["body", "params", *loc], not at the config."""
    return ValidationError.from_exception_data(
        title, [InitErrorDetails(type=PydanticCustomError("config_conflict", message), loc=loc, input=value)])


@dataclass(frozen=True)
class MemoryPart:
    """One array, network or buffer of an agent: what it is, the fields that size it, its formula, its bytes."""

    what: str
    fields: tuple[str, ...]
    formula: str
    nbytes: int


def mlp_parameters(sizes: list[int]) -> int:
    """Weights and biases of a dense network with these layer sizes (inputs first)."""
    return sum(fan_in * fan_out + fan_out for fan_in, fan_out in itertools.pairwise(sizes))


def check_memory(config: BaseModel, parts: list[MemoryPart]) -> None:
    """Refuse a config whose estimate is above MAX_AGENT_BYTES, at the fields of its largest part."""
    total = sum(part.nbytes for part in parts)
    if total <= MAX_AGENT_BYTES:
        return
    top = max(parts, key=lambda part: part.nbytes)
    gib = 1024**3
    loc = tuple(top.fields[0].split("."))
    value: Any = config
    for name in loc:
        value = getattr(value, name, None)
    raise refused(type(config).__name__, loc,
                  f"{', '.join(top.fields)}: {top.what} ({top.formula}) would take about {top.nbytes / gib:.1f} GiB, "
                  f"the agent {total / gib:.1f} GiB in all, above the {MAX_AGENT_BYTES / gib:g} GiB an agent may "
                  "take (agents.base.MAX_AGENT_BYTES)", value)


@dataclass(frozen=True)
class RemovedOption:
    """A config key taken out of the code because its experiment was rejected: `kept` is the value it held by
    default, the behaviour the code still has; `decision` is the page that keeps its figures."""

    kept: Any
    decision: str


def without_removed_options(title: str, data: Any, removed: Mapping[str, RemovedOption]) -> Any:
    """`data` (a config's input) less the removed keys that hold their kept value, so that stored policies and run
    params written with such a key still load; a removed key with any other value asks for a behaviour the code no
    longer has, and is refused with its name (pydantic's ValidationError, the key as its loc)."""
    if not isinstance(data, dict) or not data.keys() & removed.keys():
        return data
    errors = [
        InitErrorDetails(
            type=PydanticCustomError("removed_option", f"'{key}' was removed after its experiment was rejected "
                                     f"({option.decision}); only its kept value {option.kept!r} is accepted"),
            loc=(key,), input=data[key],
        )
        for key, option in removed.items()
        if key in data and not (type(data[key]) is type(option.kept) and data[key] == option.kept)
    ]
    if errors:
        raise ValidationError.from_exception_data(title, errors)
    return {key: value for key, value in data.items() if key not in removed}


@dataclass
class Progress:
    """What an agent reports while it learns: after every real step online, after every chunk of
    updates offline (`steps` then counts updates, in the unit of `learn_offline`'s budget)."""

    steps: int  # units of this call's budget done so far
    budget: int
    episodes: int  # finished training episodes (0 offline)
    last_reward: float
    last_info: dict[str, Any] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)  # algorithm-specific (losses, ...)


class Callback(Protocol):
    """Called by `learn` / `learn_offline`; returning False stops training (cancel, solved)."""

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
    """The policy's recurrent state after a step (or a reset: `state` None), told the command the env
    really sent."""
    if isinstance(policy, TracksCommands) and "commanded_state" in info:
        return policy.sync_command(state, np.asarray(info["commanded_state"], dtype=np.float64))
    return state


class CommandTracker:
    """The `track_commands` option of NAF and AE-DYNA, in one place: act on the command last sent,
    not on the read-back (stale in ~30 % of FERMI's steps, and after July 2020's resets).

    The recurrent state is (command before the last action, command now, told). Told: the env said
    what it sent (`sync_command`), so the command stands whatever the read-back. Otherwise a fresh
    read-back equals the command, a stale one the command before, and a read-back that is neither
    (the tracking went wrong) resyncs the command to it. Subclasses give the bounds."""

    def _tracking(self) -> tuple[bool, float]:
        """(track_commands, command_tolerance) of the agent's config."""
        raise NotImplementedError

    def _command_bounds(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(action high, observation low, observation high), as the env clips them."""
        raise NotImplementedError

    def next_command(self, command: NDArray[Any], action: NDArray[Any]) -> NDArray[np.float64]:
        """The setting the env commands after `action` (env units) from `command`: both clipped as the env does."""
        high, low_obs, high_obs = self._command_bounds()
        return commanded_setting(command, action, -high, high, low_obs, high_obs)

    def resync(self, previous: NDArray[Any], predicted: NDArray[Any], readback: NDArray[Any]) -> NDArray[np.float64]:
        """The tracked command after a step: `predicted` when the read-back equals it (fresh) or the
        command before (`previous`, stale); otherwise the read-back (the tracking had gone wrong)."""
        readback = np.asarray(readback, dtype=np.float64)
        tol = self._tracking()[1]
        fresh = np.abs(readback - predicted).max(axis=-1, keepdims=True) <= tol
        stale = np.abs(readback - previous).max(axis=-1, keepdims=True) <= tol
        return np.where(fresh | stale, np.asarray(predicted, dtype=np.float64), readback)

    def acting_on(self, observation: NDArray[Any], state: Any, episode_start: Any) -> NDArray[np.float32]:
        """What `predict` acts on: the tracked command when tracking with a state, else the observation.
        Rows whose episode starts now (`episode_start` True) with no synced state begin from it."""
        obs = np.asarray(observation, dtype=np.float32)
        if not self._tracking()[0] or state is None:
            return obs
        previous, predicted = (np.asarray(x, dtype=np.float64).reshape(obs.shape) for x in state[:2])
        told = len(state) > 2 and bool(state[2])
        command = predicted if told else self.resync(previous, predicted, obs)
        if episode_start is not None:
            fresh = np.asarray(episode_start, dtype=bool)
            command = np.where(fresh.reshape(-1, 1) if obs.ndim > 1 else fresh, obs, command)
        return command.astype(np.float32)

    def tracked_state(self, acting_on: NDArray[Any], action: NDArray[Any]) -> Any:
        """The recurrent state `predict` returns: None unless tracking."""
        if not self._tracking()[0]:
            return None
        return np.asarray(acting_on, dtype=np.float64), self.next_command(acting_on, action), False

    def sync_command(self, state: Any, command: NDArray[np.float64]) -> Any:
        """`TracksCommands`: the command the env reports it really sent replaces the predicted one (the
        safety layer may have held the step short); after a reset (`state` None) it starts the tracking."""
        if not self._tracking()[0]:
            return state
        if state is None:
            command = np.asarray(command, dtype=np.float64)
            return command.copy(), command.copy(), True
        previous = state[0]
        return previous, np.asarray(command, dtype=np.float64).reshape(np.shape(previous)), True


TrackCommands = Annotated[bool, Field(
    description="learn from and act on the commanded settings clip(command + a) instead of the read-backs: right "
    "for envs whose action is a change of the last command (FERMI) and whose read-backs can be stale (predict "
    "carries the command as the SB3 recurrent state)")]
CommandTolerance = Annotated[float, Field(
    gt=0, le=1, description="a read-back within this (max over axes) of the tracked command, or of the one before, "
    "confirms it; otherwise the command is resynced to the read-back (when the env does not say what it sent)")]


class CommandTrackingConfig(BaseModel):
    """The options of `CommandTracker`, declared once for every agent that has them.

    `track_commands` is on where it was measured: on the FERMI twin (30 % stale read-backs, July 2020's stale
    reset read-backs) the read-back is the previous command in a third of the transitions, which a learner takes
    as "the action did nothing". AE-DYNA's dynamics model: benchmarks/decisions/014-confirmation-per-episode-and-
    tracking.md. NAF2, twin seeds 0-4 at 1000 real steps: final true success 0.02-0.77 (median 0.15) from the
    read-backs, 0.29-1.00 over seeds 0-9 (median 0.975) from the tracked commands
    (benchmarks/decisions/023-naf2-tracked-commands-default.md). Noise-free and without lag command and read-back
    agree. Plain NAF, never measured with it, keeps it off (agents.naf.NAFConfig)."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)

    track_commands: TrackCommands = True
    command_tolerance: CommandTolerance = 1e-3


ConfigT = TypeVar("ConfigT", bound=BaseModel)

INTERRUPT_CHECK_S = 0.5  # how often a long computation asks its owner's hook (`Agent.tick`), at most


class Interrupted(Exception):
    """A long computation (a model fit, a controller's training) stopped between two of its steps because
    the agent's owner asked (`Agent.interrupt_hook`: a cancel)."""


class Agent(ABC, Generic[ConfigT]):
    """Base class of the trainable algorithms (NAF, NAF2, AE-DYNA-SAC, ME-TRPO)."""

    algorithm: ClassVar[str]
    config_class: ClassVar[type[BaseModel]]

    def __init__(self, config: ConfigT | None = None, seed: int | None = None) -> None:
        built = config if config is not None else self.config_class()
        if not isinstance(built, self.config_class):
            raise TypeError(f"{type(self).__name__} needs a {self.config_class.__name__}, got {type(built).__name__}")
        self.config: ConfigT = cast(ConfigT, built)  # checked against config_class just above
        self.seed = seed
        self.rng = np.random.default_rng(seed)
        self.observation_space: spaces.Box | None = None
        self.action_space: spaces.Box | None = None
        self.steps = 0  # real environment steps learned from, over the agent's life
        self.updates = 0  # learning updates (the unit of an offline budget), over the agent's life
        self.compute_seconds = 0.0  # wall time spent fitting, updating and choosing actions
        # The owner's hook for long computations (`tick`): told the phase, True stops it. Not saved.
        self.interrupt_hook: Callable[[str], bool] | None = None
        self._asked_at = -float("inf")

    # -- spaces ---------------------------------------------------------------------------------
    @property
    def is_setup(self) -> bool:
        return self.observation_space is not None

    def setup(self, observation_space: gym.Space[Any], action_space: gym.Space[Any]) -> None:
        """Build the agent for these spaces (once; later calls only check that they agree)."""
        if not isinstance(observation_space, spaces.Box) or not isinstance(action_space, spaces.Box):
            raise TypeError(f"{self.algorithm} needs Box observation and action spaces")
        if self.observation_space is not None and self.action_space is not None:
            same = (observation_space.shape == self.observation_space.shape
                    and action_space.shape == self.action_space.shape
                    and np.allclose(action_space.low, self.action_space.low)
                    and np.allclose(action_space.high, self.action_space.high))
            if not same:
                raise ValueError("the env's spaces differ from those the agent was built for")
            return
        self._build(observation_space, action_space)
        self.observation_space, self.action_space = observation_space, action_space

    @abstractmethod
    def _build(self, observation_space: spaces.Box, action_space: spaces.Box) -> None:
        """Create networks and buffers for the spaces (called once, by `setup`)."""

    def _check_width(self, data: Transitions) -> None:
        if self.observation_space is None or self.action_space is None:
            raise RuntimeError(f"the {self.algorithm} agent has no spaces yet: call setup(obs_space, action_space) "
                               "or learn(env, ...) first")
        obs_dim = int(np.prod(self.observation_space.shape))
        act_dim = int(np.prod(self.action_space.shape))
        if data.obs.shape[1] != obs_dim or data.actions.shape[1] != act_dim:
            raise ValueError(f"transitions have obs dim {data.obs.shape[1]} and action dim {data.actions.shape[1]}; "
                             f"the agent has {obs_dim} and {act_dim}")

    # -- compute accounting ---------------------------------------------------------------------
    @contextlib.contextmanager
    def computing(self) -> Iterator[None]:
        """Count the wall time of the block as compute."""
        tick = time.perf_counter()
        try:
            yield
        finally:
            self.compute_seconds += time.perf_counter() - tick

    def tick(self, phase: str) -> None:
        """Inside a long computation ("model_fit", "controller"): tell the owner's hook the phase, at most every
        INTERRUPT_CHECK_S, and raise `Interrupted` when it says stop. A fit of minutes between two real steps
        would otherwise show nothing and ignore a cancel until it ends."""
        hook = self.interrupt_hook
        if hook is None:
            return
        now = time.monotonic()
        if now - self._asked_at < INTERRUPT_CHECK_S:
            return
        self._asked_at = now
        if hook(phase):
            raise Interrupted(f"{self.algorithm} stopped during its {phase.replace('_', ' ')}")

    def accounting(self) -> dict[str, float]:
        """What this agent has cost so far: real steps, updates and compute seconds."""
        return {"agent_steps": float(self.steps), "agent_updates": float(self.updates),
                "compute_seconds": float(self.compute_seconds)}

    # -- the contract ---------------------------------------------------------------------------
    @abstractmethod
    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        """Train online for at most `budget` real steps of `env`."""

    @abstractmethod
    def learn_offline(self, data: Transitions, budget: int, callback: Callback | None = None) -> Self:
        """Add `data` (may be empty: train on what the agent holds), then `budget` updates on it; no env."""

    @abstractmethod
    def add_transitions(self, data: Transitions) -> None:
        """Recorded transitions (actions in env units) into the agent's data, learned from later."""

    def clear_transitions(self) -> None:
        """Forget every transition the agent holds; its weights (networks, model, controller) stay.

        A warm start from a stored policy uses it to replace the data the policy carried with a chosen
        part of the replay store (the recent part, on a drifting machine). Optional: an agent that
        cannot forget raises NotImplementedError, and the warm start then keeps the policy's own data."""
        raise NotImplementedError(f"{type(self).__name__} cannot forget its transitions")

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
