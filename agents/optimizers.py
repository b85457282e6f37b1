"""Classical optimisers behind the "correct" contract: the fallback when no policy is trained.

A correction starts from the machine's present setting and sees only the measured
intensity. SciPy proposes settings; reaching one is done in steps of at most the max step
per axis (1/12 of the window at FERMI), and every such step is one machine evaluation,
exactly as for an agent. The correction stops on a *confirmed* success (the machine's
success rule, machine_interface.success: a reading above the threshold is repeated at the
same setting until a confidence bound decides) or after `max_evals` evaluations. Machine
time is counted as writes (steps, ramps, dial-in) and readings (after each write, at the
start, for confirmation, in dial-in), both reported.

The I = 0 plateau (a spot off a screen, ~20 % of random starts) gives a local optimiser
nothing to follow, so an optimiser that ends or stalls without success is restarted:
from the best setting seen when it saw any light, else from a seeded random setting.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal

import gymnasium as gym
import numpy as np
from numpy.typing import NDArray
from scipy.optimize import minimize

from agents.base import Policy, follow_command
from machine_interface.env import MachineEnv
from machine_interface.protocol import ObjectiveReading

OptimizerName = Literal["cobyla", "nelder-mead", "powell", "peak-model"]
SCIPY_METHODS: tuple[str, ...] = ("cobyla", "nelder-mead", "powell")
# peak-model (agents/peak_model.py): a Gaussian fitted to the readings, stepped to its top
OPTIMIZERS: tuple[str, ...] = (*SCIPY_METHODS, "peak-model")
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


class _Stop(Exception):
    """Raised inside the objective to end the SciPy run (solved or out of evaluations)."""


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


class _MachineObjective(CorrectionLog):
    """The objective SciPy sees: -I at a proposed setting, reached in clipped steps."""

    def __init__(self, env: MachineEnv, max_evals: int, on_step: Callable[[CorrectionStep], None] | None) -> None:
        super().__init__(env, max_evals, on_step)
        self.calls_since_restart = 0  # proposals evaluated since the last (re)start

    def __call__(self, x: NDArray[np.float64]) -> float:
        goal = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
        self.calls_since_restart += 1
        if self.calls_since_restart > goal.size + 1 and self.best_intensity <= PLATEAU_INTENSITY:
            raise _Stop  # the first simplex saw no light: restart elsewhere instead of shrinking
        while True:
            if self.solved or self.evals >= self.max_evals:
                raise _Stop
            info = self.step_toward(goal)
            if self.solved:
                raise _Stop
            if np.allclose(self.env.commanded_state, goal, atol=1e-6):
                return -float(info["estimate"])


def _run_scipy(method: str, objective: _MachineObjective, x0: NDArray[np.float64], step: float) -> None:
    bounds = [(0.0, 1.0)] * len(x0)
    try:
        if method == "cobyla":
            minimize(
                objective, x0, method="COBYLA", bounds=bounds, options={"rhobeg": step, "tol": 1e-4, "maxiter": 10_000}
            )
        elif method == "nelder-mead":
            simplex = np.vstack([x0] + [x0 + step * np.eye(len(x0))[i] for i in range(len(x0))])
            minimize(
                objective,
                x0,
                method="Nelder-Mead",
                bounds=bounds,
                options={"initial_simplex": np.clip(simplex, 0.0, 1.0), "xatol": 1e-4, "fatol": 1e-4, "maxfev": 10_000},
            )
        elif method == "powell":
            minimize(
                objective,
                x0,
                method="Powell",
                bounds=bounds,
                options={"direc": step * np.eye(len(x0)), "xtol": 1e-3, "ftol": 1e-4, "maxfev": 10_000},
            )
        else:
            raise ValueError(f"unknown optimiser '{method}'; choose one of {', '.join(OPTIMIZERS)}")
    except _Stop:
        pass


def _machine_env(env: gym.Env[Any, Any]) -> MachineEnv:
    base = env.unwrapped
    if not isinstance(base, MachineEnv):
        raise TypeError("corrections need a Beamtune MachineEnv")
    return base


Drive = Callable[[MachineEnv, Any, NDArray[np.float32]], int]
LogFactory = Callable[[MachineEnv, int, "Callable[[CorrectionStep], None] | None"], CorrectionLog]


def _run_correction(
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
    base = _machine_env(env)
    saved_horizon = base.max_episode_steps
    base.max_episode_steps = horizon
    machine = base.machine
    writes, readings = machine.writes, machine.readings
    try:
        with machine.run():
            obs, info = env.reset(options={"from_current": True})  # through its wrappers: a recorder sees it
            objective = (log_factory or _MachineObjective)(base, max_evals, on_step)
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


def correct_with_optimizer(
    env: gym.Env[Any, Any],
    method: str = "cobyla",
    max_evals: int = 100,
    initial_step: float | None = None,
    seed: int | None = None,
    on_step: Callable[[CorrectionStep], None] | None = None,
    first_probe: FirstProbe = "centre",
    **params: Any,
) -> CorrectionResult:
    """One correction from the machine's present setting (nothing is written before the first step).
    `params` go to the peak-model method (agents/peak_model.py)."""
    if method not in OPTIMIZERS:
        raise ValueError(f"unknown optimiser '{method}'; choose one of {', '.join(OPTIMIZERS)}")
    if max_evals < 1:
        raise ValueError("max_evals must be >= 1")
    if method == "peak-model":
        from agents.peak_model import correct_with_peak_model  # it builds on this module

        return correct_with_peak_model(env, max_evals=max_evals, seed=seed, on_step=on_step, first_probe=first_probe,
                                       **params)
    if params:
        raise ValueError(f"{method} takes no parameters {sorted(params)}")

    def drive(base: MachineEnv, objective: _MachineObjective, obs: NDArray[np.float32]) -> int:
        step = float(np.min(base.max_action)) if initial_step is None else initial_step
        rng = np.random.default_rng(seed)
        restarts, probes = -1, 0
        while not objective.solved and objective.evals < max_evals:
            restarts += 1
            evals_before = objective.evals
            x0 = base.commanded_state
            if objective.best_intensity <= PLATEAU_INTENSITY:
                # No light seen: no slope to follow. Walk toward the window's centre (the configured
                # reference), then seeded random settings, stopping at the first light (`probe`).
                first = probes == 0
                x0 = objective.walk(objective.probe(rng, probes, first_probe))
                probes += 1
                if objective.solved or objective.evals >= max_evals:
                    break
                if objective.best_intensity <= PLATEAU_INTENSITY and not first:
                    continue
            elif restarts > 0:
                x0 = objective.best_state  # restart where the light was, with a smaller simplex
                step = max(step / 2.0, 1e-3)
            objective.calls_since_restart = 0
            _run_scipy(method, objective, x0, step)
            if objective.evals == evals_before:
                break  # the optimiser converged without asking for anything new
        return max(restarts, 0)

    # the evaluation budget, not the episode horizon, ends a correction
    return _run_correction(env, method, None, max_evals, on_step, drive)


def correct_with_policy(
    env: gym.Env[Any, Any],
    policy: Policy,
    max_steps: int = 10,
    method: str = "policy",
    on_step: Callable[[CorrectionStep], None] | None = None,
) -> CorrectionResult:
    """One correction driven by a trained policy (or an oracle), from the present setting."""

    def drive(base: MachineEnv, objective: _MachineObjective, obs: NDArray[np.float32]) -> int:
        # a recurrent policy's state (the tracked command), from the command in force, passed back each step
        state: Any = follow_command(policy, None, {"commanded_state": base.commanded_state.tolist()})
        start_unknown = state is None
        while not objective.solved and objective.evals < max_steps:
            first = np.array([objective.evals == 0 and start_unknown])
            action, state = policy.predict(obs, state=state, episode_start=first, deterministic=True)
            obs, info = objective.step(action)
            state = follow_command(policy, state, info)
        return 0

    return _run_correction(env, method, max_steps, max_steps, on_step, drive)


# The "correct now" method when no trained policy exists: the one that met the twin's and the
# noisy simulator's targets (benchmarks/README.md, "Confirmed success").
DEFAULT_METHOD = "peak-model"
CORRECTION_METHODS: tuple[str, ...] = (*OPTIMIZERS, "xopt-bo")


def correct_with_policy_then_optimizer(
    env: gym.Env[Any, Any],
    policy: Policy,
    max_steps: int = 100,
    hand_over_after: int = 10,
    seed: int | None = None,
) -> CorrectionResult:
    """A trained policy first; if it has not confirmed a success within `hand_over_after` steps, the
    default optimiser goes on from where the policy left the machine (its best setting, dialled in)
    for the rest of `max_steps`. A policy is verified on 10-step episodes; past them it can wander
    near the top without the success rule ever confirming (`bench shift`: 100-step corrections at a
    true intensity of 0.97-0.99), where an optimiser that models the peak from its readings confirms.
    The two parts are two safety-layer runs: a cancel in the optimiser's part applies `on_abort` from
    the setting the policy handed over."""
    first = correct_with_policy(env, policy, max_steps=min(hand_over_after, max_steps))
    if first.success or first.steps >= max_steps:
        return first
    rest = correct(env, DEFAULT_METHOD, max_evals=max_steps - first.steps, seed=seed)
    # the optimiser's step 0 is its reading where the policy left the machine: the policy's last
    trace = first.trace + [replace(step, step=step.step + first.steps) for step in rest.trace[1:]]
    result = replace(
        rest, method=f"{first.method}+{rest.method}", steps=first.steps + rest.steps,
        initial_intensity=first.initial_intensity, best_intensity=max(first.best_intensity, rest.best_intensity),
        restarts=first.restarts + rest.restarts, writes=first.writes + rest.writes,
        readings=first.readings + rest.readings, trace=trace, handed_over_after=first.steps,
    )
    result.summary = f"{rest.summary} (the policy for {first.steps} steps, then {rest.method})"
    return result


def correct(
    env: gym.Env[Any, Any],
    method: str = DEFAULT_METHOD,
    max_evals: int = 100,
    seed: int | None = None,
    on_step: Callable[[CorrectionStep], None] | None = None,
    **params: Any,
) -> CorrectionResult:
    """One correction by a named method without a trained policy (the default: `DEFAULT_METHOD`);
    `params` are the method's keyword options (e.g. `first_probe`, peak-model's `prior_weight`)."""
    if method == "xopt-bo":
        from agents.xopt_bridge import correct_with_xopt  # needs the optional dependency xopt

        return correct_with_xopt(env, max_evals=max_evals, seed=seed, on_step=on_step, **params)
    return correct_with_optimizer(env, method, max_evals=max_evals, seed=seed, on_step=on_step, **params)
