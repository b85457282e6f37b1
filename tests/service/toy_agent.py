"""A small but real agent for the service tests, registered only by the tests (and their workers).

It explores with random actions, fits log-intensity with a quadratic in the state (exact for a
Gaussian response), and steers towards the fitted maximum. It stays beside the real agents (which
tests/service/test_agents_service.py drives through the same service paths) for what they cannot
give a test in seconds: a policy that verifies at 100 % after 100 steps (NAF2 needs ~550), a step
delay that opens cancel, kill and interleaving windows, and a knob (`target_offset`) that makes a
scheduled re-training deliberately worse. It learns only from the data it is given (online or from
a dataset), so a test that trains it and then sees it solve the task checks the whole data path.
"""

from __future__ import annotations

import io
import itertools
import json
import time
from typing import Any, ClassVar, Self

import gymnasium as gym
import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from agents import registry
from agents.base import Agent, Callback, Progress
from agents.data import Transitions


class QuadFitConfig(BaseModel):
    model_config = ConfigDict(extra="forbid")

    explore_scale: float = Field(1.0, ge=0.0, le=1.0)
    step_delay_s: float = Field(0.0, ge=0.0, le=5.0)  # to give cancel / kill tests a window
    max_action: float = Field(1 / 12, gt=0.0)
    # A deliberately mis-tuned knob so that a scheduled re-training can produce a worse policy.
    target_offset: float = Field(0.0, ge=-1.0, le=1.0)


class QuadFit(Agent[QuadFitConfig]):
    algorithm: ClassVar[str] = "quadfit"
    config_class: ClassVar[type[BaseModel]] = QuadFitConfig

    def __init__(self, config: QuadFitConfig | None = None, seed: int | None = None) -> None:
        super().__init__(config, seed)
        self.states = np.zeros((0, 4))
        self.intensities = np.zeros(0)
        self.target = np.full(4, 0.5)
        self.fitted = False

    def _build(self, observation_space: gym.spaces.Box, action_space: gym.spaces.Box) -> None:
        """Nothing to build: the model is a least-squares fit."""

    # data and model
    def clear_transitions(self) -> None:
        """Forget the data; the fitted target stays until data comes in."""
        self.states, self.intensities = np.zeros((0, 4)), np.zeros(0)

    def add_transitions(self, data: Transitions) -> None:
        self.states = np.concatenate([self.states, data.next_obs])
        self.intensities = np.concatenate([self.intensities, 1.0 + data.rewards])
        self._fit()

    def _fit(self) -> None:
        keep = self.intensities > 0.02
        states, values = self.states[keep], np.log(self.intensities[keep])
        pairs = list(itertools.combinations_with_replacement(range(4), 2))
        if len(values) < 2 * (1 + 4 + len(pairs)):
            if len(self.intensities):
                self.target = self.states[int(np.argmax(self.intensities))]
            return
        features = np.column_stack([np.ones(len(states)), states, *[states[:, i] * states[:, j] for i, j in pairs]])
        coef, *_ = np.linalg.lstsq(features, values, rcond=None)
        b, quad = coef[1:5], coef[5:]
        a = np.zeros((4, 4))
        for (i, j), c in zip(pairs, quad, strict=True):
            a[i, j] += c / (1 if i == j else 2)
            a[j, i] += 0 if i == j else c / 2
        try:
            if np.all(np.linalg.eigvalsh(a) < 0):
                self.target = np.clip(np.linalg.solve(-2 * a, b), 0.0, 1.0)
                self.fitted = True
                return
        except np.linalg.LinAlgError:
            pass
        self.target = self.states[int(np.argmax(self.intensities))]

    # Agent interface
    def learn(self, env: gym.Env[Any, Any], budget: int, callback: Callback | None = None) -> Self:
        env.reset(seed=int(self.rng.integers(2**31)))  # exploration reproducible from the agent's seed
        episodes = 0
        for step in range(1, budget + 1):
            time.sleep(self.config.step_delay_s)
            action = self.rng.uniform(-1, 1, 4) * self.config.max_action * self.config.explore_scale
            next_obs, reward, terminated, truncated, info = env.step(action.astype(np.float32))
            if info.get("learnable", True):  # like NAF: a step the safety layer paused is not learned from
                self.states = np.vstack([self.states, np.asarray(next_obs, dtype=np.float64)])
                self.intensities = np.append(self.intensities, 1.0 + float(reward))
            if terminated or truncated:
                episodes += 1
                env.reset()
            if step % 10 == 0 or step == budget:
                self._fit()
            if callback is not None and not callback(self, Progress(step, budget, episodes, float(reward), info)):
                break
        self._fit()
        return self

    def learn_offline(self, data: Transitions, budget: int, callback: Callback | None = None) -> Self:
        """`budget` fitting iterations on stored data (the service's offline path)."""
        self.add_transitions(data)
        for step in range(1, budget + 1):
            time.sleep(self.config.step_delay_s)
            if callback is not None and not callback(self, Progress(step, budget, 0, 0.0, {})):
                break
        return self

    def predict(self, observation: Any, state: Any = None, episode_start: Any = None,
                deterministic: bool = True) -> tuple[Any, None]:
        goal = self.target + self.config.target_offset
        limit = self.config.max_action
        delta = np.clip(goal - np.asarray(observation, dtype=np.float64), -limit, limit)
        return delta.astype(np.float32), None

    def save(self) -> bytes:
        out = io.BytesIO()
        np.savez(out, states=self.states, intensities=self.intensities, target=self.target,
                 config=np.array(json.dumps(self.config.model_dump())),
                 rng=np.array(json.dumps(self.rng.bit_generator.state)))
        return out.getvalue()

    @classmethod
    def load(cls, data: bytes) -> Self:
        with np.load(io.BytesIO(data), allow_pickle=False) as z:
            agent = cls(QuadFitConfig.model_validate(json.loads(str(z["config"]))))
            agent.states, agent.intensities, agent.target = z["states"], z["intensities"], z["target"]
            # like the real agents, a loaded one explores on from its saved random state: a warm start from it
            # is reproducible (unseeded, the scheduler's warm-start test failed now and then in full runs)
            if "rng" in z.files:
                agent.rng.bit_generator.state = json.loads(str(z["rng"]))
        return agent


def register() -> None:
    registry.ALGORITHMS["quadfit"] = f"{__name__}:QuadFit"


register()
