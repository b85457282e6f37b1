"""Simulated FERMI seed-laser alignment: 4 piezo actuators, two CCD screens, FEL intensity.

The physics is the reference simulator of shared/DESIGN.md: spot positions p = R · raw,
a Gaussian intensity per screen that is exactly 0 once a spot leaves the screen, and the
FEL intensity as the product over the two screens (1 at the expert-tuned reference).

Every imperfection seen on the real machine in 2020 can be switched on, each one seeded
and off by default: intensity noise, read-back noise, bursty stale read-backs, frozen
intensity readings, drift of the optimum and of the peak (per write, or on the simulated clock:
machine_interface.drift), a settle delay and injected faults (beam loss, read timeouts, rejected
writes).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pydantic import ConfigDict, Field

from machine_interface.drift import WRITE_S, ClockDriftOptions, ClockMixin, reading_seconds
from machine_interface.errors import BeamUnavailable, ReadTimeout, WriteRejected
from machine_interface.protocol import ActuatorSpec, FloatArray, ObjectiveReading
from machine_interface.shared import SharedState

RAW_MIN = 0.0
RAW_MAX = 262144.0
REFERENCE = np.full(4, 131072.0)
HALF_RANGE = 3000.0
MAX_STEP = 500.0

RESPONSE_MATRIX = np.array(
    [
        [-1.5570540161682593e-5, +3.2428289038152253e-7, 0.0, 0.0],
        [+1.7061003855705661e-6, +1.3362442319301898e-5, 0.0, 0.0],
        [+3.6504472405940234e-5, -2.7883739555787350e-8, +2.1631117516360490e-5, -1.0906340491205139e-6],
        [-2.9017613830940000e-6, -2.6667704592363296e-5, -5.2804805443334150e-7, +8.0338913621924470e-6],
    ]
)
SCREEN_HALF_WIDTH = 0.1
SPOT_SIGMA = 0.04

# Shot-to-shot behaviour of the intensity monitor near the optimum (25-shot median, 2020).
DEFAULT_NOISE_FLOOR = 3e-4
# Stale read-backs on the real machine came in bursts: after a stale step the next one
# was stale with p ~0.5-0.75.
DEFAULT_LAG_PERSISTENCE = 0.6


def fermi_intensity(raw: FloatArray, optimum_raw: FloatArray = REFERENCE) -> FloatArray:
    """Noise-free intensity I/I_ref for raw settings of shape (..., 4)."""
    raw = np.asarray(raw, dtype=np.float64)
    offset = (raw - optimum_raw) @ RESPONSE_MATRIX.T  # p - p*, linear in raw
    intensity = np.ones(offset.shape[:-1])
    for screen in range(2):
        d = offset[..., 2 * screen : 2 * screen + 2]
        on_screen = np.all(np.abs(d) <= SCREEN_HALF_WIDTH, axis=-1)
        gauss = np.exp(-np.sum(d**2, axis=-1) / (2 * SPOT_SIGMA**2))
        intensity = intensity * np.where(on_screen, gauss, 0.0)
    return intensity


class FermiSimOptions(ClockDriftOptions):
    """All imperfections of the simulator; every default reproduces the ideal model."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    noise: float = Field(0.0, ge=0, description="relative intensity noise (0.03 ~ 25-shot median at FERMI)")
    noise_floor: float | None = Field(None, ge=0, description="absolute noise; 3e-4 when noise > 0")
    shots: int = Field(25, ge=1, description="shots per reading; the reading is their median")
    readback_noise: float = Field(0.0, ge=0, description="Gaussian noise on the read-back, raw counts")
    lag: float = Field(0.0, ge=0, lt=1, description="stationary probability that a read-back is stale")
    lag_persistence: float = Field(DEFAULT_LAG_PERSISTENCE, ge=0, le=1, description="P(stale | previous stale)")
    frozen: float = Field(0.0, ge=0, le=1, description="probability that the sensor repeats its last value")
    drift: float = Field(0.0, ge=0, description="random-walk std of the optimum, raw counts per write")
    peak_drift: float = Field(0.0, ge=0, description="random-walk std of the log peak intensity per write")
    settle_s: float = Field(0.0, ge=0, description="pause after each write, seconds")
    read_timeout_prob: float = Field(0.0, ge=0, le=1)
    write_reject_prob: float = Field(0.0, ge=0, le=1)
    beam_loss_prob: float = Field(0.0, ge=0, le=1, description="per write: the beam is lost ...")
    beam_loss_steps: int = Field(5, ge=1, description="... for this many writes or availability polls")
    seed: int | None = None


class FermiSim(ClockMixin, SharedState):
    """The simulated FERMI backend; implements `machine_interface.protocol.Machine`."""

    def __init__(self, options: FermiSimOptions | None = None, **kwargs: Any) -> None:
        if options is not None and kwargs:
            raise TypeError("pass either options or keyword arguments, not both")
        self.options = options if options is not None else FermiSimOptions(**kwargs)
        self._drift_rates = self.options.clock_drift_rates()
        self._actuators = tuple(
            ActuatorSpec(name=f"tt{mirror}_{axis}", lower=RAW_MIN, upper=RAW_MAX, max_step=MAX_STEP)
            for mirror in (1, 2)
            for axis in ("x", "y")
        )
        self.reseed(self.options.seed)

    # -- set-up -------------------------------------------------------------------------
    def reseed(self, seed: int | None) -> None:
        """Restart every random process (noise, lag, drift, faults) from `seed`."""
        self._rng = np.random.default_rng(seed)
        self.optimum_raw = REFERENCE.copy()
        self.peak = 1.0
        self._setting = REFERENCE.copy()
        self._previous_command = REFERENCE.copy()
        self._readback_stale = False
        self._last_reading: ObjectiveReading | None = None
        self._beam_lost_for = 0
        self._forced_timeouts = 0
        self._forced_rejections = 0
        self.writes = 0
        self._start_clock(seed)

    @property
    def actuators(self) -> tuple[ActuatorSpec, ...]:
        return self._actuators

    # -- one state across processes (machine_interface.shared) -------------------------
    # Not shared: whether *this* opener's read-back is stale. A stale read-back is a reading taken too
    # soon after one's own write; another process, or a later run, reads a settled one.
    _STATE = ("_rng", "optimum_raw", "peak", "_setting", "_previous_command", "_last_reading",
              "_beam_lost_for", "_forced_timeouts", "_forced_rejections", "writes", "clock_s", "_drift_seed")

    # -- fault injection (deterministic, for tests) -------------------------------------
    def inject_beam_loss(self, events: int) -> None:
        """The beam is off now; it returns after `events` writes or availability polls."""
        if events < 1:
            raise ValueError("a beam loss lasts at least one event")
        self._beam_lost_for = max(self._beam_lost_for, events)

    def inject_setting(self, values: FloatArray) -> None:
        """Someone else moved the machine (or it drifted there): the setting is now `values`, read back fresh."""
        command = np.clip(np.rint(np.asarray(values, dtype=np.float64)), RAW_MIN, RAW_MAX)
        if command.shape != (4,):
            raise ValueError(f"expected 4 set-points, got shape {command.shape}")
        self._setting, self._previous_command, self._readback_stale = command, command.copy(), False

    def inject_read_timeouts(self, count: int) -> None:
        self._forced_timeouts += count

    def inject_write_rejections(self, count: int) -> None:
        self._forced_rejections += count

    # -- the Machine protocol -----------------------------------------------------------
    def beam_available(self) -> bool:
        if self._beam_lost_for == 0:
            return True
        self._beam_lost_for -= 1  # a poll while the beam is off counts as time passing
        return False

    def write_actuators(self, values: FloatArray) -> None:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != (4,):
            raise ValueError(f"expected 4 set-points, got shape {values.shape}")
        if self._forced_rejections > 0:
            self._forced_rejections -= 1
            raise WriteRejected("fermi-sim: write rejected (injected fault)")
        if self.options.write_reject_prob and self._rng.random() < self.options.write_reject_prob:
            raise WriteRejected("fermi-sim: write rejected (random fault)")
        command = np.clip(np.rint(values), RAW_MIN, RAW_MAX)  # piezo counts are integers
        self._previous_command = self._setting.copy()
        self._setting = command
        self.writes += 1
        self.clock_s += WRITE_S
        self._advance_processes()
        if self.options.settle_s:
            time.sleep(self.options.settle_s)

    def read_actuators(self) -> FloatArray:
        self._maybe_time_out("actuator read-back")
        value = self._previous_command if self._readback_stale else self._setting
        if self.options.readback_noise:
            value = value + self._rng.normal(0.0, self.options.readback_noise, size=4)
        return np.asarray(value, dtype=np.float64).copy()

    def read_objective(self) -> ObjectiveReading:
        self._maybe_time_out("intensity monitor")
        if self._beam_lost_for > 0:
            raise BeamUnavailable("fermi-sim: no beam")
        true_value = self.true_intensity()
        self.clock_s += reading_seconds(self.options.shots)  # the reading belongs to the clock at its start
        if self._last_reading is not None and self.options.frozen and self._rng.random() < self.options.frozen:
            frozen = self._last_reading  # the sensor repeats its last value
            return ObjectiveReading(value=frozen.value, shots=frozen.shots, true_value=true_value)
        shots = self._shots(true_value)
        value = float(np.median(shots)) if shots else true_value
        reading = ObjectiveReading(value=value, shots=shots, true_value=true_value)
        self._last_reading = reading
        return reading

    def close(self) -> None:
        """Nothing to release for the simulator."""

    # -- simulator-only views (oracles and benchmarks use these) ------------------------
    def true_intensity(self, raw: FloatArray | None = None) -> float:
        setting = self._setting if raw is None else np.asarray(raw, dtype=np.float64)
        drift = self._clock_drift(RESPONSE_MATRIX.T @ RESPONSE_MATRIX)
        if drift is None:
            return float(self.peak * fermi_intensity(setting, self.optimum_raw))
        # The clock's drift works in the normalised window (raw = ref - 3000 + 6000 s), around the optimum.
        scale = 2 * HALF_RANGE
        point, peak = drift.base_point((setting - REFERENCE) / scale, self.clock_s,
                                       (self.optimum_raw - REFERENCE) / scale)
        return float(peak * self.peak * fermi_intensity(REFERENCE + scale * point, self.optimum_raw))

    @property
    def setting(self) -> FloatArray:
        """The commanded setting (the physical truth, whatever the read-back says)."""
        return self._setting.copy()

    # -- internals ----------------------------------------------------------------------
    def _shots(self, true_value: float) -> tuple[float, ...]:
        opts = self.options
        if not opts.noise:
            return ()
        floor = DEFAULT_NOISE_FLOOR if opts.noise_floor is None else opts.noise_floor
        # The noise is given for the median of `shots` shots: std(median) ~ sqrt(pi / (2 n)) std(shot).
        per_shot = np.sqrt(floor**2 + (opts.noise * true_value) ** 2) * np.sqrt(2 * opts.shots / np.pi)
        return tuple(float(x) for x in true_value + self._rng.normal(0.0, per_shot, size=opts.shots))

    def _advance_processes(self) -> None:
        opts = self.options
        if opts.lag:
            # Two-state Markov chain whose stationary stale fraction is `lag`.
            stay = max(opts.lag_persistence, opts.lag)
            enter = min(1.0, opts.lag * (1.0 - stay) / (1.0 - opts.lag))
            self._readback_stale = bool(self._rng.random() < (stay if self._readback_stale else enter))
        if opts.drift:
            self.optimum_raw = self.optimum_raw + self._rng.normal(0.0, opts.drift, size=4)
        if opts.peak_drift:
            self.peak = float(self.peak * np.exp(self._rng.normal(0.0, opts.peak_drift)))
        if self._beam_lost_for > 0:
            self._beam_lost_for -= 1
        if opts.beam_loss_prob and self._rng.random() < opts.beam_loss_prob:
            self._beam_lost_for = opts.beam_loss_steps

    def _maybe_time_out(self, what: str) -> None:
        if self._forced_timeouts > 0:
            self._forced_timeouts -= 1
            raise ReadTimeout(f"fermi-sim: {what} did not answer (injected fault)")
        if self.options.read_timeout_prob and self._rng.random() < self.options.read_timeout_prob:
            raise ReadTimeout(f"fermi-sim: {what} did not answer (random fault)")
