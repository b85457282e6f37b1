"""A TANGO device server that plays FERMI's seed-laser devices, for tests and demos.

Devices (names as at FERMI, any may be renamed): two tip-tilt mirrors `sim/fermi/tt1`
and `sim/fermi/tt2` with set-point attributes `tip` and `tilt`, the intensity monitor
`sim/fermi/i0` (command `GetShots(n)` returns the last n shots of its rolling buffer, so a
repeat read before a new shot is a frozen repeat; attribute `intensity` the median of 25)
and the security device `sim/fermi/charge` (attribute `charge`, command `DropBeam(seconds)`).
All four share one `SimulatedHardware`.

Run without a TANGO database: `python -m machine_interface.tango_sim_server PORT`, or
in-process through `tango.test_context.MultiDeviceTestContext(devices_info())`.
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from typing import Any

import numpy as np
from tango import AttrWriteType
from tango.server import Device, attribute, command

from machine_interface.fermi_sim import RAW_MAX, RAW_MIN
from machine_interface.hardware_sim import SimulatedHardware

_HARDWARE: SimulatedHardware | None = None


def hardware() -> SimulatedHardware:
    global _HARDWARE
    if _HARDWARE is None:
        _HARDWARE = SimulatedHardware.from_environment()
    return _HARDWARE


class TipTiltMirror(Device):
    """One mirror: two piezo axes; the read value may lag the set-point (stale read-back)."""

    def init_device(self) -> None:
        super().init_device()
        self._first_axis = 0 if self.get_name().endswith("1") else 2

    def _axis(self, offset: int) -> int:
        return self._first_axis + offset

    @attribute(dtype=float, access=AttrWriteType.READ_WRITE, min_value=str(RAW_MIN), max_value=str(RAW_MAX))
    def tip(self) -> float:
        return hardware().readback(self._axis(0))

    @tip.write  # type: ignore[no-redef]
    def tip(self, value: float) -> None:
        hardware().write(self._axis(0), value)

    @attribute(dtype=float, access=AttrWriteType.READ_WRITE, min_value=str(RAW_MIN), max_value=str(RAW_MAX))
    def tilt(self) -> float:
        return hardware().readback(self._axis(1))

    @tilt.write  # type: ignore[no-redef]
    def tilt(self, value: float) -> None:
        hardware().write(self._axis(1), value)

    @command(dtype_in=int)
    def InjectStale(self, writes: int) -> None:
        hardware().inject_stale(writes)


class IntensityMonitor(Device):
    @command(dtype_in=int, dtype_out=(float,))
    def GetShots(self, n: int) -> list[float]:
        if hardware().delay_s:
            time.sleep(hardware().delay_s)
        return hardware().shots(max(int(n), 1))

    @command(dtype_in=float)
    def SetDelay(self, seconds: float) -> None:
        """Make GetShots answer late, as a hung monitor does."""
        hardware().delay_s = float(seconds)

    @attribute(dtype=float)
    def intensity(self) -> float:
        return float(np.median(hardware().shots(25)))


class ChargeMonitor(Device):
    @attribute(dtype=float)
    def charge(self) -> float:
        return hardware().charge()

    @command(dtype_in=float)
    def DropBeam(self, seconds: float) -> None:
        hardware().drop_beam(seconds)

    @command(dtype_in=float)
    def SetCharge(self, value: float) -> None:
        """Force the charge (negative: back to the simulated value)."""
        hardware().set_charge(None if value < 0 else value)


def devices_info(prefix: str = "sim/fermi") -> list[dict[str, Any]]:
    return [
        {"class": TipTiltMirror, "devices": [{"name": f"{prefix}/tt1"}, {"name": f"{prefix}/tt2"}]},
        {"class": IntensityMonitor, "devices": [{"name": f"{prefix}/i0"}]},
        {"class": ChargeMonitor, "devices": [{"name": f"{prefix}/charge"}]},
    ]


def main() -> None:
    from tango.test_context import MultiDeviceTestContext

    port = int(sys.argv[1]) if len(sys.argv) > 1 else 0
    # cppTango takes over SIGTERM in a device server; stop cleanly on it (and on Ctrl-C) instead.
    stop = threading.Event()
    with MultiDeviceTestContext(devices_info(), port=port, host="127.0.0.1") as context:
        for signum in (signal.SIGTERM, signal.SIGINT):
            signal.signal(signum, lambda *_: stop.set())
        print(context.get_device_access("sim/fermi/tt1"), flush=True)
        stop.wait()


if __name__ == "__main__":
    main()
