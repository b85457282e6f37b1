"""The frame every correction shares, whatever drives it (SciPy, the peak model, Xopt, a policy).

A correction starts from the machine's present setting and sees only the measured
intensity. Reaching a proposed setting is done in steps of at most the max step per axis
(1/12 of the window at FERMI), and every such step is one machine evaluation, exactly as
for an agent. The correction stops on a *confirmed* success (the machine's success rule,
machine_interface.success: a reading above the threshold is repeated at the same setting
until a confidence bound decides) or after `max_evals` evaluations. Machine time is counted
as writes (steps, ramps, dial-in) and readings (after each write, at the start, for
confirmation, in dial-in), both reported. The methods live above this module
(agents.optimizers, agents.peak_model, agents.xopt_bridge); it imports none of them.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray

from machine_interface.env import MachineEnv
from machine_interface.protocol import ObjectiveReading

# Below this measured intensity the optimiser is on the plateau: no gradient to follow.
PLATEAU_INTENSITY = 0.01
FirstProbe = Literal["centre", "random"]


@dataclass
class CorrectionStep:
    step: int
    state: list[float]
    raw: list[float]
    intensity: float


@dataclass
class CorrectionResult:
    method: str
    success: bool  # a *confirmed* success at the setting left on the machine (after dial-in)
    steps: int  # machine evaluations (optimiser or policy steps, one write each) used
    initial_intensity: float
    final_intensity: float
    best_intensity: float
    restarts: int = 0
    true_final_intensity: float | None = None
    dialed_in: bool = False  # went back to the best setting seen because the last one was worse
    final_setting: list[float] = field(default_factory=list)  # raw set-points left on the machine
    confirmed: bool = False  # the success rule confirmed the final setting (False when the rule is off)
    writes: int = 0  # every actuator write of the correction: steps, ramps, dial-in
    readings: int = 0  # every acquisition of the objective: start, after writes, confirmation, dial-in
    success_rule: str = ""  # which rule decided the success (machine_interface.success)
    confirmation: dict[str, Any] | None = None  # the verdict at the final setting
    summary: str = ""  # "reached the target (confirmed by N readings)" or "did not reach it"
    trace: list[CorrectionStep] = field(default_factory=list)
    handed_over_after: int | None = None  # policy steps before the default optimiser took over (None: it did not)

    @property
    def machine_time(self) -> int:
        """Writes plus readings: what a correction costs on the machine."""
        return self.writes + self.readings

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def correction_verdict(result: dict[str, Any]) -> str:
    """The words of every correction summary (CLI, API, service): "reached the target (confirmed by
    N readings)" or "did not reach it"; a success that one reading decided (the rule off) says so."""
    if result.get("success") and result.get("confirmed"):
        readings = int((result.get("confirmation") or {}).get("readings", 1))
        return f"reached the target (confirmed by {readings} reading{'s' if readings != 1 else ''})"
    if result.get("success"):
        return f"reached the target on one reading ({result.get('success_rule') or 'success rule off'})"
    return "did not reach it"


class CorrectionLog:
    """What every correction keeps (SciPy, Xopt, a policy): evaluations, the trace, the best
    reading and whether it succeeded. One machine evaluation is one `step`."""

    def __init__(self, env: MachineEnv, max_evals: int,
                 on_step: Callable[[CorrectionStep], None] | None = None) -> None:
        self.env = env  # the machine env: where the correction reads commands, limits and the window
        self.stepper: gym.Env[Any, Any] = env  # what it steps: the env it was given, with its wrappers (recording)
        self.max_evals = max_evals
        self.on_step = on_step
        self.evals = 0
        self.solved = False
        self.last_info: dict[str, Any] = {}
        self.trace: list[CorrectionStep] = []
        self.best_intensity = -np.inf
        self.best_state = env.commanded_state
        self.samples: list[tuple[NDArray[np.float64], float]] = []  # (state, intensity) of every reading

    def record(self, info: dict[str, Any]) -> None:
        self.last_info = info
        intensity = float(info.get("estimate", info["intensity"]))  # confirmed readings, where taken
        self.samples.append((self.env.commanded_state, intensity))
        step = CorrectionStep(self.evals, self.env.commanded_state.tolist(), list(info["commanded_raw"]), intensity)
        self.trace.append(step)
        if self.on_step is not None:
            self.on_step(step)
        if intensity > self.best_intensity:
            self.best_intensity, self.best_state = intensity, self.env.commanded_state
        if info["success"]:
            self.solved = True

    def step(self, action: NDArray[Any]) -> tuple[NDArray[np.float32], dict[str, Any]]:
        """One write (the env clips it to the limits and the maximal step), counted and recorded."""
        obs, _, _, _, info = self.stepper.step(np.asarray(action, dtype=np.float32))
        self.evals += 1
        self.record(info)
        return obs, info

    def step_toward(self, goal: NDArray[np.float64]) -> dict[str, Any]:
        """One write of at most the maximal step from the present command toward `goal`."""
        delta = np.clip(goal - self.env.commanded_state, -self.env.max_action, self.env.max_action)
        return self.step(delta)[1]

    def measure(self) -> dict[str, Any]:
        """One more reading at the present setting (no write, not an evaluation), recorded."""
        info = self.env.measure()
        self.last_info = info
        value = float(info["estimate"])
        self.samples.append((self.env.commanded_state, value))
        if value > self.best_intensity:
            self.best_intensity, self.best_state = value, self.env.commanded_state
        if info["success"]:
            self.solved = True
        return info

    def walk(self, goal: NDArray[np.float64]) -> NDArray[np.float64]:
        """Step toward `goal` until the first light (or arrival, success, the budget); returns where it stopped."""
        goal = np.clip(np.asarray(goal, dtype=np.float64), 0.0, 1.0)
        while not self.solved and self.evals < self.max_evals:
            info = self.step_toward(goal)
            if float(info["estimate"]) > PLATEAU_INTENSITY or np.allclose(self.env.commanded_state, goal, atol=1e-6):
                break
        return self.env.commanded_state

    def probe(self, rng: np.random.Generator, probes: int, first_probe: FirstProbe = "centre") -> NDArray[np.float64]:
        """Where the `probes`-th walk in the dark heads: first the window's centre (the configured
        reference, the expert setting: DESIGN.md, the 2020 data's expert setting sits on the flat top),
        then seeded random settings; `first_probe="random"` for a machine whose reference is not trusted."""
        shape = self.env.commanded_state.shape
        if probes == 0 and first_probe == "centre":
            return np.full(shape, 0.5)
        return rng.uniform(0.0, 1.0, size=shape)

    def find_light(self, rng: np.random.Generator, probes: int, first_probe: FirstProbe = "centre") -> int:
        """No light seen: no slope to follow. Walk toward `probe()` settings, reading at every step
        and stopping at the first light. Returns the number of probes used."""
        while self.best_intensity <= PLATEAU_INTENSITY and not self.solved and self.evals < self.max_evals:
            self.walk(self.probe(rng, probes, first_probe))
            probes += 1
        return probes


def machine_env(env: gym.Env[Any, Any]) -> MachineEnv:
    base = env.unwrapped
    if not isinstance(base, MachineEnv):
        raise TypeError("corrections need a Beamtune MachineEnv")
    return base


Drive = Callable[[MachineEnv, Any, NDArray[np.float32]], int]
LogFactory = Callable[[MachineEnv, int, "Callable[[CorrectionStep], None] | None"], CorrectionLog]


def run_correction(
    env: gym.Env[Any, Any],
    method: str,
    horizon: int | None,
    max_evals: int,
    on_step: Callable[[CorrectionStep], None] | None,
    drive: Drive,
    log_factory: LogFactory | None = None,
) -> CorrectionResult:
    """The frame every correction shares (SciPy, Xopt, a policy): start where the machine is,
    inside a safety-layer run (so a failure or cancel applies `on_abort`), stop on a confirmed
    success, dial in at the end, and count the writes and readings of it all."""
    base = machine_env(env)
    saved_horizon = base.max_episode_steps
    base.max_episode_steps = horizon
    machine = base.machine
    writes, readings = machine.writes, machine.readings
    try:
        with machine.run():
            obs, info = env.reset(options={"from_current": True})  # through its wrappers: a recorder sees it
            objective = (log_factory or CorrectionLog)(base, max_evals, on_step)
            objective.stepper = env
            objective.record(info)
            initial_intensity = float(info["intensity"])
            restarts = drive(base, objective, obs)
            last = objective.last_info
            verdict = base.last_verdict
            final = verdict if verdict is not None else ObjectiveReading(
                value=float(last["intensity"]) * base.reference_intensity, true_value=None)
            dial = machine.dial_in(final, threshold=base.threshold * base.reference_intensity)
    finally:
        base.max_episode_steps = saved_horizon
    ref = base.reference_intensity
    true_final = dial.true_final_intensity
    rule = machine.policy.success
    result = CorrectionResult(
        method=method,
        success=dial.confirmed,
        steps=objective.evals,
        initial_intensity=initial_intensity,
        final_intensity=dial.final_intensity / ref,
        best_intensity=float(objective.best_intensity),
        restarts=restarts,
        true_final_intensity=None if true_final is None else true_final / ref,
        dialed_in=dial.moved_to_best,
        final_setting=dial.final_setting,
        confirmed=dial.confirmed and rule.mode != "off",
        writes=machine.writes - writes,
        readings=machine.readings - readings,
        success_rule=rule.summary(),
        confirmation=None if dial.confirmation is None else dial.confirmation.to_dict(),
        trace=objective.trace,
    )
    result.summary = correction_verdict(asdict(result) | {"trace": []})
    return result


