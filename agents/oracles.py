"""Controllers that know the simulator's optimum: the yardsticks of episode length.

- `StraightLineOracle`: full steps towards the optimum, each axis clipped (DESIGN: 4.16 +- 1.20 steps).
- `TimeOptimalOracle`: the fewest clipped steps that land inside the threshold region
  (DESIGN: 3.49 +- 1.17). Per decision it solves a small bounded least-squares problem:
  the smallest k for which the box reachable in k steps touches the region's ellipsoid.
Both read the optimum from the simulator behind the env, so they follow a drifting optimum.
- `TwinPeakOracle`: full steps towards the FERMI twin's fitted peak (its centre c), acting on the
  command the env sent: the twin's yardstick of what the confirmed success costs with perfect aim.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import lsq_linear

from machine_interface.env import MachineEnv
from machine_interface.fermi_sim import RESPONSE_MATRIX, SPOT_SIGMA, FermiSim
from machine_interface.fermi_twin import FermiTwin

# Aim slightly inside the region so that integer rounding of the counts cannot miss it.
REGION_MARGIN = 0.97


class _SimOracle:
    def __init__(self, env: Any) -> None:
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, MachineEnv) or not isinstance(base.machine.inner, FermiSim):
            raise TypeError("oracles need a MachineEnv over the simulated FERMI (they read its optimum)")
        self.env = base
        self.sim: FermiSim = base.machine.inner
        self.max_action = base.max_action

    def optimum_state(self) -> NDArray[np.float64]:
        return self.env.window.to_state(self.sim.optimum_raw)

    def region(self) -> tuple[NDArray[np.float64], float]:
        """Matrix A and squared radius r^2: the region is ||A (s - c)||^2 < r^2 in normalised units."""
        a = RESPONSE_MATRIX * (2.0 * self.env.window.half_range)[None, :]
        level = self.sim.peak * self.env.reference_intensity / (self.env.threshold * self.env.reference_intensity)
        r2 = 2.0 * SPOT_SIGMA**2 * np.log(max(level, 1.0 + 1e-12))
        return a, float(r2)

    def predict(
        self, observation: NDArray[np.float32], state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float32], Any]:
        s = np.asarray(observation, dtype=np.float64)
        return self._action(s).astype(np.float32), None

    def _action(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        raise NotImplementedError


def straight_step(
    s: NDArray[np.float64], goal: NDArray[np.float64], max_action: NDArray[np.float64]
) -> NDArray[np.float64]:
    """A full step towards goal: every axis moves by its limit until it arrives."""
    return np.clip(goal - s, -max_action, max_action)


class StraightLineOracle(_SimOracle):
    def _action(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        return straight_step(s, self.optimum_state(), self.max_action)


class TimeOptimalOracle(_SimOracle):
    def _action(self, s: NDArray[np.float64]) -> NDArray[np.float64]:
        c = self.optimum_state()
        a, r2 = self.region()
        target = a @ c
        for k in range(1, 64):
            lo = np.maximum(0.0, s - k * self.max_action)
            hi = np.minimum(1.0, s + k * self.max_action)
            solution = lsq_linear(a, target, bounds=(lo, hi), method="bvls")
            x = solution.x
            if np.sum((a @ (x - c)) ** 2) < REGION_MARGIN * r2:
                return np.clip((x - s) / k, -self.max_action, self.max_action)
        return straight_step(s, c, self.max_action)  # region unreachable: head for the centre


class TwinPeakOracle:
    """Straight, clipped steps to the twin's peak from the command in force (never the read-back)."""

    def __init__(self, env: Any) -> None:
        base = getattr(env, "unwrapped", env)
        if not isinstance(base, MachineEnv) or not isinstance(base.machine.inner, FermiTwin):
            raise TypeError("TwinPeakOracle needs a MachineEnv over the FERMI twin (it reads the fitted peak)")
        self.env = base
        self.peak = np.asarray(base.machine.inner.params.center, dtype=np.float64)

    def predict(
        self, observation: NDArray[np.float32], state: Any = None, episode_start: Any = None, deterministic: bool = True
    ) -> tuple[NDArray[np.float32], Any]:
        return straight_step(self.env.commanded_state, self.peak, self.env.max_action).astype(np.float32), None
