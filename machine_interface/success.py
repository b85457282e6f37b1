"""Confirmed success: the one rule that decides whether a noisy machine has reached its target.

One reading near the top of FERMI carries ~8 % noise (11 shots), against a success band
only ~8 % below the peak, so a single reading above the threshold says little. When a
reading crosses the threshold, the machine is read again at the same setting (no write)
until a one-sided confidence bound on the intensity clears the threshold ("confirmed"),
falls clearly below it ("below": the upper bound is under the threshold), or the cap of
extra readings is reached ("undecided", not a success). The same rule, turned around,
keeps the safety layer's intensity floor from aborting on one noisy low reading.

Where the noise comes from (`noise_source`):
- "shots": the backend returns the shots of each reading (FERMI's sensor, the simulators
  with noise). The estimate is the mean of all *distinct* shots seen at the setting, its
  error their standard deviation over sqrt(count): this uses the shots the sensor really
  took, needs no assumed noise level, and handles FERMI's rolling buffer ("the last N
  shots"): a repeat that holds no new shot (a frozen reading) adds nothing and is counted
  as discarded, a partly overlapping one adds only its new shots.
- "configured": `noise` (relative std of one reading) from the machines file, for scalar
  objectives; 0 means the readings are exact (the noise-free simulator), so one reading
  decides.
- "repeats": no shots and no configured level: the spread of the repeated readings
  (Student-t bound); an exact repeat of a scalar value is taken as frozen and discarded.
`mode = "off"` keeps the single-reading rule (one reading above the threshold is a success)
and every summary says so.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import stats

from machine_interface.protocol import ObjectiveReading

SuccessMode = Literal["confirm", "off"]
NoiseSource = Literal["shots", "configured", "repeats", "off"]
Outcome = Literal["confirmed", "below", "undecided", "single"]
Direction = Literal["above", "below"]


class SuccessConfig(BaseModel):
    """`[machines.success]` in the machines file: how a success is confirmed on this machine."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: SuccessMode = Field("confirm", description="'confirm' (repeat readings) or 'off' (one reading decides)")
    confidence: float = Field(0.99, gt=0.5, lt=1.0, description="one-sided confidence of the bound")
    max_readings: int = Field(8, ge=1, description="extra readings at the same setting before giving up")
    min_readings: int = Field(
        2, ge=1, description="readings with new data at the setting before a verdict (the first included)"
    )
    use_first: bool = Field(
        False, description="count the reading that crossed the threshold (it was selected for being high)"
    )
    spending: Literal["run", "attempt"] = Field(
        "run", description="'run': the confidence holds over all attempts of a run; 'attempt': each alone"
    )
    max_frozen: int = Field(5, ge=0, description="frozen repeats tolerated (discarded) before giving up")
    noise: float | None = Field(
        None, ge=0, description="relative noise of one reading when the backend gives no shots (0: exact)"
    )
    wait_s: float = Field(
        0.0, ge=0, description="pause before each extra reading, for new shots (FERMI: ~0.02 s x shots)"
    )

    def summary(self) -> str:
        """One phrase for every run summary: which rule decided the success."""
        if self.mode == "off":
            return "success rule off: one reading above the threshold counts as success"
        return f"confirmed success: {self.confidence:.0%} one-sided bound, up to {self.max_readings} extra readings"


@dataclass
class Estimate:
    """The intensity at one setting from its readings: value and one-sided bounds."""

    value: float
    lower: float
    upper: float
    samples: int  # shots (noise from shots) or readings (otherwise) behind the estimate
    source: NoiseSource


@dataclass
class Confirmation:
    """The verdict of the rule at one setting."""

    outcome: Outcome
    estimate: float  # best estimate of the intensity (raw units), e.g. the mean of the shots
    lower: float
    upper: float
    readings: int  # readings at this setting that the verdict used (the first one included)
    extra_readings: int  # readings taken for the verdict (machine time), frozen ones included
    frozen: int  # repeats that held no new shot and were discarded
    source: NoiseSource
    true_value: float | None = None  # simulators only: the noise-free intensity at the setting
    values: list[float] = field(default_factory=list)
    # what the verdict was built on, so that a later attempt at the same setting can go on from it
    pool: tuple[list[ObjectiveReading], list[float]] = field(default=([], []), repr=False)

    @property
    def confirmed(self) -> bool:
        return self.outcome in ("confirmed", "single")

    def to_dict(self) -> dict[str, Any]:
        return {
            "outcome": self.outcome, "confirmed": self.confirmed, "estimate": self.estimate, "lower": self.lower,
            "upper": self.upper, "readings": self.readings, "extra_readings": self.extra_readings,
            "frozen": self.frozen, "source": self.source,
        }


def new_shots(previous: Sequence[float], shots: Sequence[float]) -> tuple[float, ...]:
    """The shots of `shots` that `previous` did not hold, for a sensor returning its last N shots.

    A rolling buffer shifted by k shots repeats the previous reading's last N - k shots at its
    start; the smallest such k is the number of new shots (0: a frozen repeat)."""
    prev, cur = tuple(previous), tuple(shots)
    if not prev:
        return cur
    for k in range(len(cur) + 1):
        overlap = len(cur) - k
        if overlap <= len(prev) and cur[:overlap] == prev[len(prev) - overlap:]:
            return cur[overlap:]
    return cur


class SuccessRule:
    """The confirmation rule of one machine (its `SuccessConfig`), applied at one setting."""

    def __init__(self, config: SuccessConfig | None = None) -> None:
        self.config = config or SuccessConfig()

    @property
    def off(self) -> bool:
        return self.config.mode == "off"

    def exact(self, reading: ObjectiveReading) -> bool:
        """One reading decides: the rule is off, or the machine declares its readings exact."""
        return self.off or (not reading.shots and self.config.noise == 0)

    def repeats(self, previous: ObjectiveReading | None, reading: ObjectiveReading) -> bool:
        """`reading` holds nothing new after `previous`: no new shot, or the same noisy scalar value.
        A frozen sensor after a write reports the old setting's intensity, which must not be learned."""
        if previous is None or self.exact(reading):
            return False
        if reading.shots or previous.shots:
            return not new_shots(previous.shots, reading.shots)
        return reading.value == previous.value

    def alpha(self, attempt: int = 1) -> float:
        """The error allowed to the `attempt`-th verdict of a run. A controller that hovers just
        below the threshold asks again and again; spending (1 - confidence) * 6 / (pi k)^2 on the
        k-th attempt keeps the chance of *any* false confirmation in a run below 1 - confidence."""
        base = 1.0 - self.config.confidence
        return base if self.config.spending == "attempt" else base * 6.0 / (np.pi * max(attempt, 1)) ** 2

    def estimate(
        self, readings: Sequence[ObjectiveReading], shots: Sequence[float], attempt: int = 1
    ) -> Estimate:
        """The intensity and its one-sided bounds from the readings (and distinct shots) at one setting."""
        alpha = self.alpha(attempt)
        if shots and len(shots) >= 2:
            x = np.asarray(shots, dtype=np.float64)
            mean, sem = float(x.mean()), float(x.std(ddof=1) / np.sqrt(x.size))
            q = float(stats.t.ppf(1.0 - alpha, x.size - 1))
            return Estimate(mean, mean - q * sem, mean + q * sem, int(x.size), "shots")
        values = np.asarray([r.value for r in readings], dtype=np.float64)
        mean = float(values.mean())
        if self.config.noise is not None:
            sem = self.config.noise * abs(mean) / np.sqrt(values.size)
            q = float(stats.norm.ppf(1.0 - alpha))
            return Estimate(mean, mean - q * sem, mean + q * sem, int(values.size), "configured")
        if values.size < 2:
            return Estimate(mean, -np.inf, np.inf, int(values.size), "repeats")
        sem = float(values.std(ddof=1) / np.sqrt(values.size))
        q = float(stats.t.ppf(1.0 - alpha, values.size - 1))
        return Estimate(mean, mean - q * sem, mean + q * sem, int(values.size), "repeats")

    def decide(
        self, first: ObjectiveReading, threshold: float, read: Callable[[], ObjectiveReading],
        direction: Direction = "above", attempt: int = 1,
        pool: tuple[list[ObjectiveReading], list[float]] | None = None,
    ) -> Confirmation:
        """Read again (through `read`, no write) until the bound decides whether the intensity is
        above `threshold` (`direction="above"`: a success) or below it (`"below"`: the floor).
        `pool`: the readings and shots an earlier verdict took at this same setting (no write since),
        unbiased samples of it that this attempt goes on from."""
        if self.exact(first):
            return Confirmation("single", first.value, first.value, first.value, 1, 0, 0,
                                "off" if self.off else "configured", first.true_value, [first.value])
        readings = list(pool[0]) if pool else []
        shots = list(pool[1]) if pool else []
        if self.config.use_first:
            readings.append(first)
            shots.extend(new_shots(readings[-2].shots, first.shots) if len(readings) > 1 else first.shots)
        extra = frozen = 0
        last = first
        while True:
            if not readings:
                est = Estimate(first.value, -np.inf, np.inf, 0, "shots" if first.shots else "repeats")
            else:
                est = self.estimate(readings, shots, attempt)
            if len(readings) < self.config.min_readings:
                outcome: Outcome | None = None
            elif direction == "above":
                if est.lower > threshold:
                    outcome = "confirmed"
                elif est.upper < threshold:
                    outcome = "below"
                else:
                    outcome = None
            else:  # the floor: "confirmed" means the intensity really is below the threshold
                if est.upper < threshold:
                    outcome = "confirmed"
                elif est.lower > threshold:
                    outcome = "below"
                else:
                    outcome = None
            if outcome is None and (extra - frozen >= self.config.max_readings or frozen > self.config.max_frozen):
                outcome = "undecided"
            if outcome is not None:
                return Confirmation(outcome, est.value, est.lower, est.upper, len(readings), extra, frozen,
                                    est.source, last.true_value, [r.value for r in readings], (readings, shots))
            if self.config.wait_s:
                time.sleep(self.config.wait_s)
            reading = read()
            extra += 1
            if reading.shots or last.shots:
                fresh = new_shots(last.shots, reading.shots)
            else:  # a scalar objective: an exact repeat of a noisy value is a frozen sensor
                fresh = () if reading.value == last.value else (reading.value,)
            last = reading
            if not fresh:
                frozen += 1  # a frozen repeat: the sensor has nothing new to say
                continue
            readings.append(reading)
            shots.extend(fresh if reading.shots else ())
