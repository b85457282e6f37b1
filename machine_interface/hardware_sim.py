"""The simulated FERMI hardware behind the TANGO device server and the EPICS IOC used in tests.

It speaks per-axis set-points (as a control system does), keeps the fermi_sim physics for
the intensity, and reproduces what an adapter must survive: read-backs that lag the
set-point for a few reads, a bunch charge that drops and returns, and a server restart
(the set-points persist in a state file, as the piezo keeps its position when the
server process dies).

The intensity monitor is a rolling buffer, as FERMI's: shots are fired at `shot_rate_hz`
whether anyone reads or not, each with the intensity of the setting at its time, and a
read returns the *last* N of them. A read repeated before a new shot was fired returns
the same shots (a frozen repeat, which the success rule must recognise); one taken soon
after a write still holds shots of the previous setting. The sensor's pedestal noise
(3e-4, as measured in 2020) is always there, so two readings are never identical by chance.

Options come as JSON in $BEAMTUNE_HW_SIM (the servers run in their own processes):
`noise` (relative, for a 25-shot median), `lag` (probability a write leaves its read-back
stale), `stale_reads` (reads a stale read-back lasts), `charge` (nominal, pC), `seed`,
`state_file` (JSON file the set-points persist in), `write_log` (a file every axis write is
appended to, "axis value" per line: the machine side's own record, which tests compare with
Beamtune's audit log), `shot_rate_hz` (default 10 kHz, fast enough for tests without a settle
time; FERMI fires at 50 Hz), `buffer` (shots kept, 100).
"""

from __future__ import annotations

import json
import os
import threading
import time
from collections import deque
from pathlib import Path
from typing import Any

import numpy as np

from machine_interface.fermi_sim import DEFAULT_NOISE_FLOOR, REFERENCE, fermi_intensity

ENV_VAR = "BEAMTUNE_HW_SIM"
AXES = 4


class SimulatedHardware:
    """Four piezo axes, an intensity monitor and a bunch-charge monitor; thread-safe."""

    def __init__(self, options: dict[str, Any] | None = None) -> None:
        opts = dict(options or {})
        self.noise = float(opts.get("noise", 0.0))
        self.lag = float(opts.get("lag", 0.0))
        self.stale_reads = int(opts.get("stale_reads", 1))
        self.nominal_charge = float(opts.get("charge", 250.0))
        self.state_file = Path(opts["state_file"]) if opts.get("state_file") else None
        self.write_log = Path(opts["write_log"]) if opts.get("write_log") else None
        self._rng = np.random.default_rng(opts.get("seed"))
        self._lock = threading.Lock()
        self.setpoints = REFERENCE.copy()
        if self.state_file is not None and self.state_file.exists():
            self.setpoints = np.asarray(json.loads(self.state_file.read_text())["setpoints"], dtype=np.float64)
        self._stale_value = self.setpoints.copy()
        self._stale_left = np.zeros(AXES, dtype=int)
        self._forced_stale = np.zeros(AXES, dtype=int)
        self._drop_until = 0.0
        self._charge_override: float | None = None
        self.delay_s = 0.0  # the intensity monitor answers this late (a hung device)
        self.writes = 0
        self.stale_writes = 0
        self.shot_rate_hz = float(opts.get("shot_rate_hz", 10_000.0))
        self._buffer: deque[float] = deque(maxlen=int(opts.get("buffer", 100)))
        self._fire(self._buffer.maxlen or 1)
        self._next_shot = time.monotonic() + 1.0 / self.shot_rate_hz
        self._persist()

    @classmethod
    def from_environment(cls) -> SimulatedHardware:
        return cls(json.loads(os.environ.get(ENV_VAR, "{}")))

    # -- actuators -------------------------------------------------------------------------
    def write(self, axis: int, value: float) -> None:
        with self._lock:
            self._advance()  # the shots fired so far belong to the setting before this write
            previous = float(self.setpoints[axis])
            self.setpoints[axis] = float(np.rint(value))
            self.writes += 1
            if self.write_log is not None:
                with self.write_log.open("a") as log:
                    log.write(f"{axis} {self.setpoints[axis]:.0f}\n")
            if self._forced_stale[axis] > 0 or (self.lag and self._rng.random() < self.lag):
                self._forced_stale[axis] = max(self._forced_stale[axis] - 1, 0)
                self._stale_value[axis] = previous
                self._stale_left[axis] = self.stale_reads
                self.stale_writes += 1
            else:
                self._stale_left[axis] = 0
            self._persist()

    def _persist(self) -> None:
        if self.state_file is not None:
            # `writes`: axis writes this server received, so tests can count writes on the machine side
            self.state_file.write_text(json.dumps({"setpoints": self.setpoints.tolist(), "writes": self.writes}))

    def setpoint(self, axis: int) -> float:
        return float(self.setpoints[axis])

    def readback(self, axis: int) -> float:
        """The set-point, or the previous one while a stale read-back lasts."""
        with self._lock:
            if self._stale_left[axis] > 0:
                self._stale_left[axis] -= 1
                return float(self._stale_value[axis])
            return float(self.setpoints[axis])

    def inject_stale(self, writes: int) -> None:
        """The next `writes` writes of every axis leave a stale read-back."""
        with self._lock:
            self._forced_stale[:] = writes

    # -- beam ------------------------------------------------------------------------------
    def charge(self) -> float:
        if self._charge_override is not None:
            return self._charge_override
        return 0.0 if time.monotonic() < self._drop_until else self.nominal_charge

    def drop_beam(self, seconds: float) -> None:
        self._drop_until = time.monotonic() + seconds

    def set_charge(self, value: float | None) -> None:
        self._charge_override = value

    # -- intensity -------------------------------------------------------------------------
    def true_intensity(self) -> float:
        if self.charge() < 0.5 * self.nominal_charge:
            return 0.0
        return float(fermi_intensity(self.setpoints))

    def shots(self, n: int) -> list[float]:
        """The last `n` shots of the intensity monitor's rolling buffer (median of 25: noise `noise`)."""
        with self._lock:
            self._advance()
            return list(self._buffer)[-n:]

    def _advance(self) -> None:
        """Fire the shots due since the last call (the lock is held)."""
        now = time.monotonic()
        if now < self._next_shot:
            return
        due = int((now - self._next_shot) * self.shot_rate_hz) + 1
        self._next_shot += due / self.shot_rate_hz
        self._fire(min(due, self._buffer.maxlen or due))

    def _fire(self, count: int) -> None:
        true = self.true_intensity()
        # `noise` is that of a 25-shot median: std(median of N) ~ sqrt(pi / (2 N)) std(shot)
        per_shot = np.sqrt(DEFAULT_NOISE_FLOOR**2 + (self.noise * true) ** 2) * np.sqrt(2 * 25 / np.pi)
        self._buffer.extend(float(x) for x in true + self._rng.normal(0.0, per_shot, size=count))
