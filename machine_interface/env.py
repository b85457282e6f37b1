"""A gymnasium environment over any `Machine`, seen through its `SafeMachine`.

Observation: actuator read-backs normalised to [0, 1] over the window (float32).
Action: a normalised change of the set-points, clipped to +-max_step (1/12 at FERMI),
applied to the last *commanded* setting (the env knows what it sent; a stale read-back
must not drag the machine back). Reward -(1 - I/I_ref) of the step's reading; terminated
on a *confirmed* success: a reading above the threshold is followed by repeated readings
at the same setting until the machine's success rule (machine_interface.success) decides.
Those readings are part of the step (they do not consume `max_episode_steps`);
info["readings"] counts them, info["confirmation"] holds the verdict and info["estimate"]
the intensity it measured. Truncated after `max_episode_steps` steps.

The safety layer may pause a step while the beam is off (info["paused"], and
info["learnable"] False: store or learn from such a transition only if you must) or end
it with `RunAborted` (no transition at all); info["readback_stale"] says whether the
read-back after this step's write disagreed with the command. A *frozen* reading (the sensor
repeats its previous reading: no new shot, July 2020's 1.2 %) is marked info["frozen"] and is
not learnable either: its intensity belongs to the setting before the write.
"""

from __future__ import annotations

from typing import Any, SupportsFloat

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from machine_interface.protocol import FloatArray, ObjectiveReading
from machine_interface.safety import SafeMachine, Window
from machine_interface.success import Confirmation

Obs = NDArray[np.float32]


class MachineEnv(gym.Env[Obs, Obs]):
    metadata = {"render_modes": []}  # noqa: RUF012  (gymnasium declares it as an instance attribute)

    def __init__(
        self,
        machine: SafeMachine,
        window: Window,
        *,
        max_episode_steps: int | None = 10,
        threshold: float = 0.95,
        reference_intensity: float = 1.0,
    ) -> None:
        if max_episode_steps is not None and max_episode_steps < 1:
            raise ValueError("max_episode_steps must be >= 1")
        if not threshold > 0.0:
            raise ValueError("threshold must be positive")
        self.machine = machine
        self.window = window
        self.max_episode_steps = max_episode_steps
        self.threshold = threshold
        self.reference_intensity = reference_intensity
        n = len(machine.actuators)
        self.max_action = machine.max_step / (2.0 * window.half_range)
        high = self.max_action.astype(np.float32)
        self.observation_space = spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float32)
        self.action_space = spaces.Box(-high, high, dtype=np.float32)
        self._command = np.full(n, 0.5)
        self._steps = 0
        self.last_verdict: Confirmation | None = None  # the success rule's verdict on the last reading

    # -- gymnasium API ----------------------------------------------------------------------
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Obs, dict[str, Any]]:
        super().reset(seed=seed)
        if seed is not None:
            self.machine.reseed(seed)
        options = options or {}
        unknown = set(options) - {"state", "from_current"}
        if unknown:
            raise ValueError(f"unknown reset option(s): {sorted(unknown)}; use 'state' or 'from_current'")
        if "state" in options and options.get("from_current"):
            raise ValueError("reset options 'state' and 'from_current' exclude each other")
        if options.get("from_current"):
            # A correction on a real machine starts where the machine is: write nothing. The safety
            # layer's last command (when it has one) stays: adopting a read-back that may be stale would
            # lose where the machine really is, and a move from outside is caught by its read-back check.
            self._command = self._clip_state(self.window.to_state(self.machine.current_command()))
        else:
            if "state" in options:
                start = np.asarray(options["state"], dtype=np.float64)
                if start.shape != self._command.shape or not np.all(np.isfinite(start)):
                    raise ValueError(
                        f"reset state must be {self._command.size} finite numbers, got {options['state']!r}"
                    )
            else:
                start = self.np_random.uniform(0.0, 1.0, size=self._command.shape)
            self.machine.move_to(self.window.to_raw(self._clip_state(start)))
            self._command = self._clip_state(self.window.to_state(self.machine.current_command()))
        self._steps = 0
        self.machine.restart_confirmations()  # an episode is one correction: its own error budget
        pauses, readings = self.machine.pauses, self.machine.readings
        reading = self.machine.read_objective()
        obs, info = self._observe(reading, self._judge(reading))
        info["paused"] = self.machine.pauses != pauses
        info["readings"] = self.machine.readings - readings
        return obs, info

    def step(self, action: Obs) -> tuple[Obs, SupportsFloat, bool, bool, dict[str, Any]]:
        self.machine.write_actuators(self.set_point_for(action))
        self._command = self._clip_state(self.window.to_state(self.machine.current_command()))
        self._steps += 1
        pauses, stale, readings = self.machine.pauses, self.machine.readback.stale, self.machine.readings
        previous = self.machine.last_reading  # whatever was read last, a confirmation's readings included
        reading = self.machine.read_objective()  # pauses while the beam is off; RunAborted ends the step
        obs, info = self._observe(reading, self._judge(reading))
        info["readings"] = self.machine.readings - readings
        # A step interrupted by a beam pause is measured again after the settle time, but its
        # transition is not trusted for learning; the service and agents honour `learnable`.
        info["paused"] = self.machine.pauses != pauses
        info["frozen"] = self.machine.success_rule.repeats(previous, reading)
        info["learnable"] = not (info["paused"] or info["frozen"])
        info["readback_stale"] = self.machine.readback.stale != stale
        reward = -(1.0 - info["intensity"])
        terminated = bool(info["success"])
        truncated = bool(
            not terminated and self.max_episode_steps is not None and self._steps >= self.max_episode_steps
        )
        return obs, reward, terminated, truncated, info

    def measure(self) -> dict[str, Any]:
        """Read the objective again at the present setting (no write, not a step) and judge it as a
        step's reading is judged; for controllers that average readings near the top."""
        readings = self.machine.readings
        reading = self.machine.read_objective()
        _, info = self._observe(reading, self._judge(reading))
        info["readings"] = self.machine.readings - readings
        return info

    # -- helpers ----------------------------------------------------------------------------
    def clip_action(self, action: Any) -> FloatArray:
        """The normalised change a step really applies: the action clipped to +-max_action."""
        return np.clip(np.asarray(action, dtype=np.float64).reshape(self._command.shape), -self.max_action,
                       self.max_action)

    def set_point_for(self, action: Any) -> FloatArray:
        """The raw set-point a step with `action` asks the safety layer for (which may hold it shorter:
        `machine.safe_target`); the one mapping from actions to the machine, for steps and advice alike."""
        return self.window.to_raw(self._clip_state(self._command + self.clip_action(action)))

    @property
    def commanded_state(self) -> FloatArray:
        """The normalised setting last sent (not the possibly stale read-back)."""
        return self._command.copy()

    @property
    def steps(self) -> int:
        return self._steps

    def _judge(self, reading: ObjectiveReading) -> Confirmation | None:
        """The success rule's verdict when the reading crosses the threshold (None below it)."""
        threshold = self.threshold * self.reference_intensity
        self.last_verdict = self.machine.confirm(reading, threshold) if reading.value > threshold else None
        return self.last_verdict

    def _observe(
        self, reading: ObjectiveReading, verdict: Confirmation | None = None
    ) -> tuple[Obs, dict[str, Any]]:
        raw = self.machine.read_actuators()
        obs = self._clip_state(self.window.to_state(raw)).astype(np.float32)
        intensity = reading.value / self.reference_intensity
        estimate = intensity if verdict is None else verdict.estimate / self.reference_intensity
        info: dict[str, Any] = {
            "intensity": intensity,
            "estimate": estimate,
            "success": verdict is not None and verdict.confirmed,
            "confirmation": None if verdict is None else verdict.to_dict(),
            "raw_actuators": raw.tolist(),
            "commanded_raw": self.machine.current_command().tolist(),
            # what the env really sent, normalised: the safety layer may have held a step short of the
            # action (a stale read-back must not allow a double step), which no agent can predict
            "commanded_state": self._clip_state(self.window.to_state(self.machine.current_command())).tolist(),
            "shots": list(reading.shots),
        }
        if reading.true_value is not None:
            true_intensity = reading.true_value / self.reference_intensity
            info["true_intensity"] = true_intensity
            info["true_success"] = bool(true_intensity > self.threshold)
        return obs, info

    @staticmethod
    def _clip_state(state: FloatArray) -> FloatArray:
        return np.clip(np.asarray(state, dtype=np.float64), 0.0, 1.0)
