"""Drift of the FERMI landscape on a simulated clock, shared by the simulator and the twin.

The real landscape moves with time, not with the number of writes: the 2020 July runs predict each
other with R^2 0.77-0.89, and by October/November the ridge had turned by ~40 deg (cross-day R^2
below 0). A simulated machine therefore carries a clock (`clock_s`, seconds since its reseed, part
of its shared state) that every write and every reading advances at FERMI's timing, and idle time
advances explicitly (`advance_clock`). The timing of one step at FERMI is 0.5 s + 0.02 s x shots
+ 0.25 s; it is split as

- a **write**: 0.5 s (the piezos move and settle),
- a **reading**: 0.02 s x shots (the shots at 50 Hz) + 0.25 s (the sensor's read-out),

so one write plus one reading costs the whole 1.25 s for 25 shots (0.97 s for July's 11 shots).
Read-backs and beam polls cost nothing.

The landscape at clock t is the base landscape seen through a drifted frame. With d the displacement
of the (normalised) state from the drifted optimum c0 + offset(t):

    I_t(s) = peak(t) * I_0(c0 + Q(t)^T d / width(t)),     d = s - c0 - offset(t)

- offset(t): a 4-D random walk (std `optimum` per sqrt(hour), normalised window units), reflected
  so that the optimum stays inside [0.1, 0.9] of the window;
- Q(t): a rotation by `rotation` deg/h x t in the plane of the landscape's stiffest direction and
  one of its flat directions (which one, and the sense, drawn from the seed): the ridge's stiff
  subspace turns by exactly that angle (its largest principal angle), as between July and October;
- width(t), peak(t): log random walks (std `width`, `peak` per sqrt(hour)); the peak's is reflected
  inside +-3 % (`PEAK_BOUND`; the 2020 halves differ by 2 %), so that 95 % of the reference stays
  reachable: a FEL whose intensity fell for good is re-referenced by its operators, not chased.

The random walks are sampled on a fixed grid of knots (`KNOT_S`) from generators keyed by (seed,
chunk) and interpolated linearly, so the landscape is a pure function of the seed and the clock:
the same whatever sequence of writes, readings and idle time brought the clock there. The drift's
seed is the backend's `seed` option (none: drawn once, from its own generator, so the noise streams
are those of a machine without a clock). `reseed(seed)` of a private backend restarts everything,
the clock and the drift with it (as it always restarted the per-write drift); a shared machine's
reseed restarts only the noise (machine_interface.shared): its clock, drift seed and landscape stay.

Regimes (`REGIMES`), derived from the 2020 buffers by `benchmarks/drift_regimes.py` (figures in
benchmarks/decisions/035-drift-regimes.md):

- ``day``: the mild drift within a day. Fitting the twin on each chronological half of the
  2020-07-20 buffers (one session, 957 transitions, no timestamps: >= 15 min of machine time),
  the halves' stiff subspaces differ by 3.4 deg / 0.8 deg, the centre along the stiff directions
  by 0.011, the widths by <= 6 %, the peak by 2 %: no more than two random halves of the same data
  differ (2.1 deg, 0.020), i.e. within the fitting noise. What the session does show is in the
  prediction: one chronological half predicts the other with R^2 0.85-0.86, random halves each
  other with 0.92. The rates are therefore set on the prediction: the noise-free landscape 24 h
  later predicts the first on the July states with R^2 0.83 (median of 10 seeds, 0.68-0.90; the
  middle of July's 0.77-0.89), mostly through the optimum's walk (0.006 per sqrt(h)), with a
  rotation (0.25 deg/h, 6 deg a day) below what one session can resolve.
- ``month``: July to October/November compressed into a 24 h shift: the ridge turns 40 deg in
  24 h (1.67 deg/h; the figure of the 2020 cross-day fits, which are not among these buffers) and
  the walks are twice the day's. The rotation alone puts R^2(24 h) at -0.32 (every seed below 0);
  with the walks the median is -0.57 (-1.14 to 0.22 over 10 seeds), R^2(8 h) 0.66, R^2(1 h) 0.98.

The rates were not tuned on any benchmark of the agents (`beamtune bench shift`).
"""

from __future__ import annotations

from functools import lru_cache
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

DriftRegime = Literal["none", "day", "month"]
KNOT_S = 60.0  # random walks are sampled every simulated minute
CHUNK = 256  # knots per generator
CENTRE_BOX = (0.1, 0.9)  # the drifted optimum stays reachable inside the window
PEAK_BOUND = 0.03  # the log peak walks inside +-3 %: the 95 % target stays reachable (module docstring)

# FERMI's timing of one step, split between the write and the reading (see the module docstring).
WRITE_S = 0.5
READ_BASE_S = 0.25
SHOT_S = 0.02


def reading_seconds(shots: int) -> float:
    return SHOT_S * shots + READ_BASE_S


class DriftRates(BaseModel):
    """Rates of the drift on the clock; all zero is a landscape that never moves."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    optimum: float = Field(0.0, ge=0, description="random walk of the optimum, normalised units per sqrt(hour)")
    rotation: float = Field(0.0, description="rotation of the ridge, degrees per hour")
    width: float = Field(0.0, ge=0, description="log random walk of the ridge's width, per sqrt(hour)")
    peak: float = Field(0.0, ge=0, description="log random walk of the peak intensity, per sqrt(hour)")

    @property
    def active(self) -> bool:
        return bool(self.optimum or self.rotation or self.width or self.peak)


REGIMES: dict[str, DriftRates] = {
    "none": DriftRates(),
    "day": DriftRates(optimum=0.006, rotation=0.25, width=0.02, peak=0.01),
    "month": DriftRates(optimum=0.012, rotation=40.0 / 24.0, width=0.04, peak=0.02),
}


def drift_rates(
    regime: DriftRegime, *, optimum: float | None = None, rotation: float | None = None,
    width: float | None = None, peak: float | None = None,
) -> DriftRates:
    """The preset of `regime` with every explicitly given rate in its place."""
    given = {"optimum": optimum, "rotation": rotation, "width": width, "peak": peak}
    return REGIMES[regime].model_copy(update={k: v for k, v in given.items() if v is not None})


def _reflect(value: Any, lo: float, hi: float) -> Any:
    """`value` folded back into [lo, hi] (a walk reflected at the bounds)."""
    span = hi - lo
    folded = np.mod(np.asarray(value, dtype=np.float64) - lo, 2 * span)
    return lo + np.where(folded > span, 2 * span - folded, folded)


@lru_cache(maxsize=4096)
def _chunk(seed: int, index: int) -> NDArray[np.float64]:
    """Standard normal increments of knots [index*CHUNK, (index+1)*CHUNK): 4 centre, width, peak."""
    return np.random.default_rng([seed, 0xD21F7, index]).standard_normal((CHUNK, 6))


class ClockDrift:
    """The drifted frame at any clock time: a pure function of (rates, seed, base curvature)."""

    def __init__(self, rates: DriftRates, seed: int, curvature: NDArray[np.float64]) -> None:
        self.rates, self.seed = rates, int(seed)
        eigval, eigvec = np.linalg.eigh(np.asarray(curvature, dtype=np.float64))
        order = np.argsort(eigval)[::-1]
        rng = np.random.default_rng([self.seed, 0x2074])
        stiff = eigvec[:, order[0]]
        flat = eigvec[:, order[int(rng.integers(2, len(order)))]]  # one of the two flattest directions
        self._plane = (stiff, flat)
        self._sense = 1.0 if rng.random() < 0.5 else -1.0
        self._cum: NDArray[np.float64] = np.zeros((1, 6))  # walk values at knots 0, 1, ...

    @property
    def active(self) -> bool:
        return self.rates.active

    def _walk(self, clock_s: float) -> NDArray[np.float64]:
        """The 6 unit-rate random walks (per sqrt(hour)) at the clock, linear between knots."""
        position = max(clock_s, 0.0) / KNOT_S
        knot = int(position)
        while len(self._cum) <= knot + 1:
            start = len(self._cum) - 1
            increments = _chunk(self.seed, start // CHUNK)[start % CHUNK :] * np.sqrt(KNOT_S / 3600.0)
            self._cum = np.vstack([self._cum, self._cum[-1] + np.cumsum(increments, axis=0)])
        frac = position - knot
        return np.asarray((1 - frac) * self._cum[knot] + frac * self._cum[knot + 1], dtype=np.float64)

    def frame(self, clock_s: float, centre: NDArray[np.float64]) -> tuple[
        NDArray[np.float64], NDArray[np.float64], float, float
    ]:
        """(optimum, Q, width, peak) at the clock for a base optimum `centre` (normalised)."""
        walk = self._walk(clock_s)
        r = self.rates
        optimum = _reflect(centre + r.optimum * walk[:4], *CENTRE_BOX) if r.optimum > 0 else centre
        angle = np.radians(r.rotation * clock_s / 3600.0) * self._sense
        u, v = self._plane
        rotation = (np.eye(len(u)) + (np.cos(angle) - 1) * (np.outer(u, u) + np.outer(v, v))
                    + np.sin(angle) * (np.outer(v, u) - np.outer(u, v)))
        return optimum, rotation, float(np.exp(r.width * walk[4])), float(np.exp(_reflect(r.peak * walk[5],
                                                                                           -PEAK_BOUND, PEAK_BOUND)))

    def base_point(self, states: NDArray[np.float64], clock_s: float, centre: NDArray[np.float64]) -> tuple[
        NDArray[np.float64], float
    ]:
        """Where the base landscape is evaluated for `states` (normalised, (..., 4)) at the clock,
        and the factor of the peak: I_t(s) = peak * I_0(point)."""
        optimum, rotation, width, peak = self.frame(clock_s, centre)
        d = np.asarray(states, dtype=np.float64) - optimum
        return centre + (d @ rotation) / width, peak  # row vectors: d @ Q = (Q^T d)^T


class ClockDriftOptions(BaseModel):
    """The drift-on-a-clock fields both simulated backends take: a preset and explicit rates over it."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    drift_regime: DriftRegime = Field(
        "none", description="drift on the simulated clock: 'day' (mild, within a day of 2020), 'month' (July to "
        "October compressed into 24 h) or 'none'; the rates below override the preset's"
    )
    drift_optimum_per_sqrt_h: float | None = Field(None, ge=0, description="optimum random walk, window units/sqrt(h)")
    drift_rotation_deg_per_h: float | None = Field(None, description="ridge rotation, degrees per hour")
    drift_width_per_sqrt_h: float | None = Field(None, ge=0, description="log width random walk per sqrt(h)")
    drift_peak_per_sqrt_h: float | None = Field(None, ge=0, description="log peak random walk per sqrt(h)")

    def clock_drift_rates(self) -> DriftRates:
        return drift_rates(self.drift_regime, optimum=self.drift_optimum_per_sqrt_h,
                           rotation=self.drift_rotation_deg_per_h, width=self.drift_width_per_sqrt_h,
                           peak=self.drift_peak_per_sqrt_h)


class ClockMixin:
    """The clock of a simulated backend: `clock_s` and `_drift_seed` belong in its `_STATE`."""

    clock_s: float
    _drift_seed: int
    _drift_rates: DriftRates  # set by the backend from its options, before its first reseed
    _drift: ClockDrift | None = None

    def _start_clock(self, seed: int | None) -> None:
        self.clock_s = 0.0
        # Its own generator: the noise streams stay exactly those of a machine without a clock.
        self._drift_seed = int(seed) if seed is not None else int(np.random.default_rng().integers(2**62))

    def advance_clock(self, seconds: float) -> None:
        """Idle time between events (no write, no reading): the landscape drifts on."""
        if not np.isfinite(seconds) or seconds < 0:
            raise ValueError(f"the clock only moves forward: {seconds!r} s")
        self.clock_s = float(self.clock_s + seconds)

    def _clock_drift(self, curvature: NDArray[np.float64]) -> ClockDrift | None:
        """The drift of this clock (None: the landscape stands still), rebuilt when a restored
        state brings another seed."""
        if not self._drift_rates.active:
            return None
        if self._drift is None or self._drift.seed != self._drift_seed:
            self._drift = ClockDrift(self._drift_rates, self._drift_seed, curvature)
        return self._drift
