"""A FERMI twin fitted to the real July 2020 replay buffers, refittable on a lab's own logs.

Landscape (normalised state s in [0, 1]^4 over the window the data was taken in):
    I(s) = amp * exp(-(q / 2) ** beta),   q = (s - c)^T A (s - c),   A = L L^T
a super-Gaussian ridge; the intensity belongs to the *commanded* state clip(obs1 + acts),
not to the read-back obs2, which was stale in ~30 % of the July transitions; I = 1 + reward.

Besides the landscape, the fit measures the imperfections the twin replays: intensity
noise (relative near the top, a pedestal far from it), stale read-backs (their fraction
and burst persistence), frozen readings (an exact repeat of the previous value) and the
read-back noise. `fit_twin()` returns the parameters and a report with held-out R^2 on
a random and on a chronological split; `FermiTwin` is the backend that replays them.
"""

from __future__ import annotations

import functools
import json
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field
from scipy.optimize import least_squares

from machine_interface.drift import WRITE_S, ClockDriftOptions, ClockMixin, reading_seconds
from machine_interface.fermi_sim import HALF_RANGE, MAX_STEP, RAW_MAX, RAW_MIN, REFERENCE
from machine_interface.protocol import ActuatorSpec, FloatArray, ObjectiveReading
from machine_interface.shared import SharedState

DEFAULT_PARAMS = Path(__file__).with_name("data") / "fermi_2020_twin.json"
STALE_TOLERANCE = 5e-4  # normalised; the read-back noise is ~1.5e-4 (about one raw count)


class TwinParams(BaseModel):
    """A fitted twin: the landscape and the imperfections measured in the same data."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    amp: float = Field(gt=0)
    beta: float = Field(gt=0)
    center: list[float] = Field(min_length=1)
    A: list[list[float]]
    reference: list[float] = Field(default_factory=lambda: REFERENCE.tolist(), description="raw window centre")
    half_range: float = Field(HALF_RANGE, gt=0, description="raw window half width of the data")
    noise: float = Field(0.0, ge=0, description="relative intensity noise near the top (one reading)")
    noise_floor: float = Field(0.0, ge=0, description="absolute noise far from the top (pedestal)")
    pedestal: float = Field(0.0, description="mean reading far from the top")
    shots: int = Field(11, ge=1, description="shots per reading in the data")
    lag: float = Field(0.0, ge=0, lt=1, description="fraction of stale read-backs")
    lag_persistence: float = Field(0.0, ge=0, le=1, description="P(stale | previous stale)")
    frozen: float = Field(0.0, ge=0, le=1, description="fraction of readings that repeat the previous one")
    reset_stale: float = Field(
        0.0, ge=0, le=1, description="fraction of reset read-backs that return the previous episode's final state"
    )
    readback_noise: float = Field(0.0, ge=0, description="read-back noise, normalised units")

    def matrix(self) -> NDArray[np.float64]:
        return np.asarray(self.A, dtype=np.float64)

    def intensity(self, states: FloatArray) -> FloatArray:
        return twin_intensity(np.asarray(states, dtype=np.float64), self.amp, self.beta,
                              np.asarray(self.center), self.matrix())

    def sigmas(self) -> tuple[list[float], list[list[float]]]:
        """Widths (1/sqrt of A's eigenvalues, stiffest first) and their directions."""
        eigval, eigvec = np.linalg.eigh(self.matrix())
        order = np.argsort(eigval)[::-1]
        widths = [float(1.0 / np.sqrt(v)) if v > 0 else float("inf") for v in eigval[order]]
        return widths, eigvec[:, order].T.tolist()

    @classmethod
    def load(cls, path: str | Path) -> TwinParams:
        data = json.loads(Path(path).read_text())
        return cls.model_validate(data.get("params", data))


def twin_intensity(
    states: FloatArray, amp: float, beta: float, center: FloatArray, matrix: NDArray[np.float64]
) -> FloatArray:
    d = states - center
    q = np.maximum(np.einsum("...i,ij,...j->...", d, matrix, d), 0.0)
    with np.errstate(over="ignore"):  # far in the dark (q / 2) ** beta overflows to inf: exp(-inf) = 0, as it should
        return np.asarray(amp * np.exp(-((q / 2.0) ** beta)), dtype=np.float64)


# -- fitting ---------------------------------------------------------------------------------
# theta = (amp, log beta, c (n), tril(L) with log diagonal (n(n+1)/2)[, pedestal]): A = L L^T is
# positive definite by construction, so q = (s-c)^T A (s-c) = |L^T (s-c)|^2. With the pedestal
# (17 parameters for n = 4) the model is I = p + amp * exp(-(q/2)^beta), the physics peer of
# `bench model` and the prior of the physics-residual dynamics model; without it, the twin's.
@functools.cache
def _tril_and_diagonal(n: int) -> tuple[tuple[NDArray[np.intp], ...], tuple[NDArray[np.intp], ...]]:
    """The index arrays of L's lower triangle and diagonal, made once per n: a least-squares fit
    unpacks theta ~10^5 times, and np.tril_indices alone was a fifth of a fit's time."""
    return np.tril_indices(n), np.diag_indices(n)


def _unpack(theta: FloatArray, n: int) -> tuple[float, float, FloatArray, NDArray[np.float64]]:
    amp, beta = float(theta[0]), float(np.exp(theta[1]))
    center = theta[2 : 2 + n]
    tril, diagonal = _tril_and_diagonal(n)
    lower = np.zeros((n, n))
    lower[tril] = theta[2 + n : 2 + n + n * (n + 1) // 2]
    lower[diagonal] = np.exp(lower[diagonal])  # positive diagonal: A positive definite
    return amp, beta, center, lower @ lower.T


def _pack(amp: float, beta: float, center: FloatArray, matrix: NDArray[np.float64]) -> FloatArray:
    n = len(center)
    tril, diagonal = _tril_and_diagonal(n)
    lower = np.linalg.cholesky(matrix + 1e-12 * np.eye(n))
    lower[diagonal] = np.log(lower[diagonal])
    return np.concatenate([[amp, np.log(beta)], center, lower[tril]])


def ridge_size(n: int, pedestal: bool) -> int:
    """Parameters of the ridge in n dimensions: 2 + n + n(n+1)/2, plus one for the pedestal."""
    return 2 + n + n * (n + 1) // 2 + int(pedestal)


def ridge_intensity(states: FloatArray, theta: FloatArray) -> FloatArray:
    """The ridge at `states` for a packed theta (with or without the pedestal, told by its length)."""
    n = states.shape[-1]
    amp, beta, center, matrix = _unpack(theta, n)
    pedestal = float(theta[-1]) if len(theta) == ridge_size(n, True) else 0.0
    return twin_intensity(states, amp, beta, center, matrix) + pedestal


def fit_landscape(
    states: FloatArray, intensity: FloatArray, seed: int = 0, *, pedestal: bool = False, restarts: int = 5,
    weights: FloatArray | None = None, center_bounds: tuple[FloatArray, FloatArray] | None = None,
) -> tuple[FloatArray, float]:
    """Least-squares fit of (amp, beta, c, A[, p]) from `restarts` starts; returns (theta, cost).

    Four starts on a grid (widths 0.1 and 0.25, beta 1 and 2, at the centre of the top decile)
    and `restarts - 4` seeded random ones around it; `weights` (one per row, e.g. 1/variance)
    make it weighted least squares; `center_bounds` (low, high) keep the centre c inside them (a
    fit to data that has not reached the peak can put it anywhere). The twin's fit is the default
    (no pedestal, 5 starts, c free).
    """
    if restarts < 5:
        raise ValueError("the fit needs at least 5 starts (4 on the grid, 1 random)")
    n = states.shape[1]
    rng = np.random.default_rng(seed)
    top = states[intensity >= np.quantile(intensity, 0.9)]
    centre0 = top.mean(axis=0) if len(top) else states.mean(axis=0)
    base = float(np.quantile(intensity, 0.1)) if pedestal else 0.0
    amp0 = float(intensity.max()) - base if pedestal else 1.0
    starts = [_pack(amp0, beta, centre0, np.eye(n) / width**2) for width in (0.1, 0.25) for beta in (1.0, 2.0)]
    starts += [_pack(amp0, 1.0, np.clip(centre0 + rng.normal(0, 0.1, n), 0, 1), np.eye(n) / 0.2**2)
               for _ in range(restarts - 4)]
    if pedestal:
        starts = [np.r_[theta0, base] for theta0 in starts]
    lower_bounds = np.full(len(starts[0]), -np.inf)
    upper_bounds = np.full(len(starts[0]), np.inf)
    if center_bounds is not None:
        lower_bounds[2 : 2 + n], upper_bounds[2 : 2 + n] = center_bounds
        inside = (lower_bounds[2 : 2 + n] + upper_bounds[2 : 2 + n]) / 2.0
        for theta0 in starts:  # least squares starts strictly inside its bounds
            theta0[2 : 2 + n] = np.where((theta0[2 : 2 + n] > lower_bounds[2 : 2 + n])
                                         & (theta0[2 : 2 + n] < upper_bounds[2 : 2 + n]), theta0[2 : 2 + n], inside)
    root_w = np.ones(len(intensity)) if weights is None else np.sqrt(np.asarray(weights, dtype=np.float64))

    def residuals(theta: FloatArray) -> FloatArray:
        return root_w * (ridge_intensity(states, theta) - intensity)

    best: Any = None
    for theta0 in starts:
        result = least_squares(residuals, theta0, method="trf", max_nfev=4000, bounds=(lower_bounds, upper_bounds))
        if best is None or result.cost < best.cost:
            best = result
    return np.asarray(best.x), float(best.cost)


def r_squared(prediction: FloatArray, target: FloatArray) -> float:
    total = float(np.sum((target - np.mean(target)) ** 2))
    return 1.0 - float(np.sum((target - prediction) ** 2)) / total if total > 0 else float("nan")


def _robust_std(values: FloatArray) -> float:
    if values.size < 2:
        return 0.0
    return float(1.4826 * np.median(np.abs(values - np.median(values))))


def _reset_stale(obs: FloatArray, command: FloatArray, next_obs: FloatArray, done: FloatArray | None) -> float:
    """Of the episodes that follow an ended one, the fraction whose first read-back is still the
    previous episode's final state (its command or its read-back, within the stale tolerance)."""
    if done is None or len(done) < 2:
        return 0.0
    ends = np.flatnonzero(np.asarray(done[:-1]) > 0.5)
    if not ends.size:
        return 0.0
    first = obs[ends + 1]
    near = lambda ref: np.max(np.abs(first - ref), axis=1) < STALE_TOLERANCE  # noqa: E731
    return float(np.mean(near(command[ends]) | near(next_obs[ends])))


def _measure_imperfections(obs: FloatArray, actions: FloatArray, next_obs: FloatArray,
                           intensity: FloatArray, predicted: FloatArray,
                           done: FloatArray | None = None) -> dict[str, float]:
    command = np.clip(obs + actions, 0.0, 1.0)
    deviation = np.max(np.abs(next_obs - command), axis=1)
    stale = deviation > STALE_TOLERANCE
    # A new episode starts where obs does not continue from the previous read-back.
    continues = np.r_[False, np.all(np.abs(obs[1:] - next_obs[:-1]) < 1e-9, axis=1)]
    after_stale = stale[1:][stale[:-1] & continues[1:]]
    fresh = ~stale
    near_top, far = predicted > 0.7, predicted < 0.01
    relative = (intensity[near_top] - predicted[near_top]) / predicted[near_top]
    return {
        "lag": float(stale.mean()),
        "lag_persistence": float(after_stale.mean()) if after_stale.size else 0.0,
        "frozen": float(np.mean(intensity[1:] == intensity[:-1])) if len(intensity) > 1 else 0.0,
        "reset_stale": _reset_stale(obs, command, next_obs, done),
        "readback_noise": float(np.std(next_obs[fresh] - command[fresh])) if fresh.any() else 0.0,
        # Residuals also hold what the model misses (drift, misfit): a robust width (MAD) is
        # closer to the sensor's own noise than the standard deviation, reported beside it.
        "noise": _robust_std(relative),
        "noise_residual_std": float(np.std(relative)) if relative.size > 1 else 0.0,
        "noise_floor": _robust_std(intensity[far]),
        "pedestal": float(np.mean(intensity[far])) if far.any() else 0.0,
    }


def fit_twin(
    obs: FloatArray, actions: FloatArray, next_obs: FloatArray, intensity: FloatArray,
    *, seed: int = 0, held_out: float = 0.2, shots: int = 11, sources: Sequence[str] = (),
    done: FloatArray | None = None,
) -> tuple[TwinParams, dict[str, Any]]:
    """Fit on all the data; judge the model by held-out R^2 on a random and a chronological split."""
    started = time.perf_counter()
    states = np.clip(obs + actions, 0.0, 1.0)  # the intensity belongs to the commanded state
    n_rows, n = states.shape
    cut = round(n_rows * (1 - held_out))
    order = np.random.default_rng(seed).permutation(n_rows)
    splits = {"random": (order[:cut], order[cut:]), "chronological": (np.arange(cut), np.arange(cut, n_rows))}
    held: dict[str, Any] = {}
    for name, (train, test) in splits.items():
        theta, _ = fit_landscape(states[train], intensity[train], seed)
        amp, beta, center, matrix = _unpack(theta, n)
        held[name] = {
            "train": len(train), "test": len(test),
            "r2_test": r_squared(twin_intensity(states[test], amp, beta, center, matrix), intensity[test]),
            "r2_train": r_squared(twin_intensity(states[train], amp, beta, center, matrix), intensity[train]),
        }
    theta, _ = fit_landscape(states, intensity, seed)
    amp, beta, center, matrix = _unpack(theta, n)
    predicted = twin_intensity(states, amp, beta, center, matrix)
    imperfections = _measure_imperfections(obs, actions, next_obs, intensity, predicted, done)
    replayed = {k: v for k, v in imperfections.items() if k in TwinParams.model_fields}
    params = TwinParams(amp=amp, beta=beta, center=center.tolist(), A=matrix.tolist(), shots=shots, **replayed)
    widths, directions = params.sigmas()
    report: dict[str, Any] = {
        "sources": list(sources),
        "transitions": n_rows,
        "seed": seed,
        "model": "I = amp * exp(-(q/2)^beta), q = (s-c)^T A (s-c), s = clip(obs1 + acts, 0, 1), I = 1 + reward",
        "r2_all": r_squared(predicted, intensity),
        "held_out": held,
        "sigmas": widths,
        "directions": directions,
        "imperfections": imperfections,
        "fit_seconds": round(time.perf_counter() - started, 2),
    }
    return params, report


# -- the backend -----------------------------------------------------------------------------
class FermiTwinOptions(ClockDriftOptions):
    """Which of the measured imperfections to replay; a parameters file to load; drift on the clock."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    params: str | None = Field(None, description="parameters file (JSON from `beamtune twin fit`); default: July 2020")
    noise: bool = True
    lag: bool = True
    frozen: bool = True
    readback_noise: bool = True
    # Off by default: the safety layer checks the read-back before every write of a ramp and takes one
    # that is several commands behind for a move from outside (MovedFromOutside), which would stop a
    # quarter of the resets. On, the twin replays July's reset read-backs for whoever wants to test that.
    reset_stale: bool = Field(True, description="replay July's reset read-backs that return the previous state")
    settle_s: float = Field(0.0, ge=0)
    seed: int | None = None


class FermiTwin(ClockMixin, SharedState):
    """The fitted twin as a `Machine`: raw counts in, the fitted intensity (with noise) out."""

    def __init__(self, options: FermiTwinOptions | None = None, params: TwinParams | None = None) -> None:
        self.options = options or FermiTwinOptions()
        self.params = params or TwinParams.load(self.options.params or DEFAULT_PARAMS)
        self._drift_rates = self.options.clock_drift_rates()
        self._reference = np.asarray(self.params.reference, dtype=np.float64)
        self._scale = 2.0 * self.params.half_range
        self._actuators = tuple(
            ActuatorSpec(f"tt{m}_{axis}", RAW_MIN, RAW_MAX, MAX_STEP) for m in (1, 2) for axis in ("x", "y")
        )
        self.reseed(self.options.seed)

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return self._actuators

    def reseed(self, seed: int | None) -> None:
        self._rng = np.random.default_rng(seed)
        self._setting = self._reference.copy()
        self._previous = self._reference.copy()
        self._stale = False
        self._last: ObjectiveReading | None = None
        self._measured = self._setting.copy()  # the setting of the last reading (an episode's end)
        self._writes_since_reading = 0
        self._reset_stale = False
        self._reset_value = self._setting.copy()
        self._start_clock(seed)

    # -- one state across processes (machine_interface.shared) -------------------------
    # Not shared: this opener's stale read-backs (`_stale`, `_reset_stale`), as for the simulator.
    _STATE = ("_rng", "_setting", "_previous", "_last", "_measured", "_writes_since_reading", "_reset_value",
              "clock_s", "_drift_seed")

    def inject_setting(self, values: FloatArray) -> None:
        """Someone else moved the machine: the setting is now `values`, read back fresh."""
        command = np.clip(np.rint(np.asarray(values, dtype=np.float64)), RAW_MIN, RAW_MAX)
        self._setting, self._previous, self._stale, self._reset_stale = command, command.copy(), False, False

    def to_state(self, raw: FloatArray) -> FloatArray:
        return (np.asarray(raw, dtype=np.float64) - self._reference) / self._scale + 0.5

    def true_intensity(self, raw: FloatArray | None = None) -> float:
        state = self.to_state(self._setting if raw is None else raw)
        drift = self._clock_drift(self.params.matrix())
        if drift is None:
            return float(self.params.intensity(state))
        point, peak = drift.base_point(state, self.clock_s, np.asarray(self.params.center, dtype=np.float64))
        return float(peak * self.params.intensity(point))

    @property
    def setting(self) -> FloatArray:
        return self._setting.copy()

    def write_actuators(self, values: FloatArray) -> None:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (len(self._actuators),):
            raise ValueError(f"expected {len(self._actuators)} set-points, got shape {values.shape}")
        self._previous, self._setting = self._setting, np.clip(np.rint(values), RAW_MIN, RAW_MAX)
        self.clock_s += WRITE_S
        p = self.params
        # A reset is a ramp of writes without a reading between them; in July 2020 its read-back
        # returned the previous episode's final state (the setting of the last reading) now and
        # then, until the next write. One draw per ramp, on its second write.
        self._writes_since_reading += 1
        if self._writes_since_reading == 1:
            self._reset_stale = False
        elif self._writes_since_reading == 2 and self.options.reset_stale and p.reset_stale:
            self._reset_stale = bool(self._rng.random() < p.reset_stale)
            self._reset_value = self._measured.copy()
        if self.options.lag and p.lag:
            # Bursty staleness: a two-state chain with the measured fraction and persistence.
            stay = max(p.lag_persistence, p.lag)
            enter = min(1.0, p.lag * (1.0 - stay) / (1.0 - p.lag)) if stay < 1 else p.lag
            self._stale = bool(self._rng.random() < (stay if self._stale else enter))
        if self.options.settle_s:
            time.sleep(self.options.settle_s)

    def read_actuators(self) -> FloatArray:
        value = self._reset_value if self._reset_stale else self._previous if self._stale else self._setting
        if self.options.readback_noise and self.params.readback_noise:
            value = value + self._rng.normal(0.0, self.params.readback_noise * self._scale, size=value.shape)
        return np.asarray(value, dtype=np.float64).copy()

    def read_objective(self) -> ObjectiveReading:
        true = self.true_intensity()
        p = self.params
        self.clock_s += reading_seconds(p.shots)  # the reading belongs to the clock at its start
        if self._writes_since_reading:
            self._measured, self._writes_since_reading = self._setting.copy(), 0
        if self._last is not None and self.options.frozen and p.frozen and self._rng.random() < p.frozen:
            return ObjectiveReading(self._last.value, self._last.shots, true)
        if self.options.noise and (p.noise or p.noise_floor):
            # `noise` is the spread of one reading (the median of `shots` shots); std(median of N)
            # ~ sqrt(pi / (2 N)) std(shot), so one shot spreads sqrt(2 N / pi) times more.
            sigma = np.sqrt(p.noise_floor**2 + (p.noise * true) ** 2) * np.sqrt(2 * p.shots / np.pi)
            shots = tuple(float(x) for x in true + p.pedestal + self._rng.normal(0.0, sigma, size=p.shots))
            reading = ObjectiveReading(float(np.median(shots)), shots, true)
        else:
            reading = ObjectiveReading(true, (), true)
        self._last = reading
        return reading

    def beam_available(self) -> bool:
        return True

    def close(self) -> None:
        """Nothing to release."""
