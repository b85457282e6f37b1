"""Beamtune machine environments as CERN `cernml.coi` optimisation problems (GeOFF can drive them).

`CoiOptEnv(env)` is both the gymnasium env (GeOFF's RL side can run a Beamtune policy: the
same observations and actions) and a `SingleOptimizable` (GeOFF's numerical optimisers):
`optimization_space` is the normalised actuator window [0, 1]^n, `get_initial_params()` the
present commanded setting (nothing is written), `compute_single_objective(x)` moves there
in steps of at most `max_action` per axis through `SafeMachine` (every write clipped,
recorded, audited like any other) and returns 1 - I/I_ref (cernml minimises).

Works with whichever gymnasium is installed: it uses only `gymnasium.Wrapper` and
`spaces.Box`, and registers itself with cernml.coi's abstract classes when that package
imports (cernml-coi 0.9.6 needs gymnasium < 1, so that is a separate environment: `make coi-venv`).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from machine_interface.env import MachineEnv


class CoiOptEnv(gym.Wrapper):
    """An `OptEnv` (gymnasium env + single-objective optimisation problem) over a Beamtune MachineEnv."""

    objective_name = "1 - intensity / reference"
    constraints: tuple[Any, ...] = ()
    constraint_names: tuple[str, ...] = ()

    def __init__(self, env: gym.Env[Any, Any], max_moves: int = 1000) -> None:
        super().__init__(env)
        base = env.unwrapped
        if not isinstance(base, MachineEnv):
            raise TypeError("CoiOptEnv wraps a Beamtune MachineEnv")
        self.base = base
        self.max_moves = max_moves  # per objective call: a bound on writes, whatever the optimiser asks
        n = base.commanded_state.size
        self.optimization_space = spaces.Box(0.0, 1.0, shape=(n,), dtype=np.float64)
        self.param_names = tuple(spec.name for spec in base.machine.actuators)
        self.metadata = {
            **dict(getattr(env, "metadata", {}) or {}),
            "render_modes": [],
            "cern.machine": _no_machine(),
            "cern.japc": False,
            "cern.cancellable": False,
        }
        self.evaluations = 0  # machine writes made by compute_single_objective

    def get_initial_params(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> NDArray[Any]:
        """The present commanded setting, normalised (read only: nothing is sent)."""
        if seed is not None:
            self.optimization_space.seed(seed)
        return np.clip(self.base.commanded_state, 0.0, 1.0).astype(np.float64)

    def compute_single_objective(self, params: NDArray[Any]) -> float:
        goal = np.clip(np.asarray(params, dtype=np.float64), 0.0, 1.0)
        saved = self.base.max_episode_steps
        self.base.max_episode_steps = None  # an optimiser's walk is not an RL episode
        try:
            info: dict[str, Any] = {}
            for _ in range(self.max_moves):
                delta = np.clip(goal - self.base.commanded_state, -self.base.max_action, self.base.max_action)
                _, _, _, _, info = self.base.step(delta.astype(np.float32))
                self.evaluations += 1
                if np.allclose(self.base.commanded_state, goal, atol=1e-9):
                    break
        finally:
            self.base.max_episode_steps = saved
        return float(1.0 - info["intensity"])


def _no_machine() -> Any:
    try:
        from cernml.coi import Machine

        return Machine.NO_MACHINE
    except Exception:  # cernml-coi absent or unimportable (it needs gymnasium < 1)
        return "no_machine"


def _register() -> None:
    try:
        from cernml import coi
    except Exception:
        return
    for abc in ("SingleOptimizable", "OptEnv"):
        cls = getattr(coi, abc, None)
        if cls is not None and hasattr(cls, "register"):
            cls.register(CoiOptEnv)


_register()
