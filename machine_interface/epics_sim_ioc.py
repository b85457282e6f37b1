# mypy: disable-error-code="no-redef,untyped-decorator,misc"
"""A caproto IOC that plays FERMI's seed-laser PVs over Channel Access, for tests and demos.

PVs (prefix `FERMI:` by default): `TT{1,2}:{TIP,TILT}:SP` set-points and `...:RB`
read-backs (which may lag, see `SimulatedHardware`), `I0` (median of 25 shots),
`I0:SHOTS` (waveform of the last 25 shots of the rolling buffer), `CHARGE` (bunch charge, pC),
`CHARGE:DROP` (write seconds: the beam is off that long), `STALE` (write n: the
next n writes leave stale read-backs) and `I0:DELAY` (write seconds: `I0:SHOTS`
answers that late).

Run bound to loopback on a chosen port:
`EPICS_CA_SERVER_PORT=5999 EPICS_CAS_INTF_ADDR_LIST=127.0.0.1 python -m machine_interface.epics_sim_ioc`
"""

from __future__ import annotations

import argparse
import asyncio
import logging
from typing import Any

import numpy as np
from caproto import ChannelType
from caproto.asyncio.server import run
from caproto.server import PVGroup, pvproperty

from machine_interface.hardware_sim import SimulatedHardware

SHOTS = 25
HW = SimulatedHardware.from_environment()


def _axis_pvs(axis: int, name: str) -> tuple[Any, Any]:
    """A set-point PV writing the hardware and a read-back PV reading it."""

    async def put_sp(group: PVGroup, instance: Any, value: float) -> float:
        HW.write(axis, float(value))
        return HW.setpoint(axis)

    async def get_sp(group: PVGroup, instance: Any) -> float:
        return HW.setpoint(axis)

    async def get_rb(group: PVGroup, instance: Any) -> float:
        return HW.readback(axis)

    sp = pvproperty(name=f"{name}:SP", value=0.0, dtype=ChannelType.DOUBLE, lower_ctrl_limit=0.0,
                    upper_ctrl_limit=262144.0, put=put_sp, get=get_sp)
    rb = pvproperty(name=f"{name}:RB", value=0.0, dtype=ChannelType.DOUBLE, read_only=True, get=get_rb)
    return sp, rb


class FermiIOC(PVGroup):
    tt1_tip_sp, tt1_tip_rb = _axis_pvs(0, "TT1:TIP")
    tt1_tilt_sp, tt1_tilt_rb = _axis_pvs(1, "TT1:TILT")
    tt2_tip_sp, tt2_tip_rb = _axis_pvs(2, "TT2:TIP")
    tt2_tilt_sp, tt2_tilt_rb = _axis_pvs(3, "TT2:TILT")

    i0 = pvproperty(name="I0", value=0.0, read_only=True)
    shots = pvproperty(name="I0:SHOTS", value=[0.0] * SHOTS, max_length=SHOTS, read_only=True)
    charge = pvproperty(name="CHARGE", value=0.0, read_only=True)
    drop = pvproperty(name="CHARGE:DROP", value=0.0)
    stale = pvproperty(name="STALE", value=0)
    delay = pvproperty(name="I0:DELAY", value=0.0)

    @i0.getter
    async def i0(self, instance: Any) -> float:
        return float(np.median(HW.shots(SHOTS)))

    @shots.getter
    async def shots(self, instance: Any) -> list[float]:
        if HW.delay_s:
            await asyncio.sleep(HW.delay_s)  # a hung monitor answers late
        return HW.shots(SHOTS)

    @delay.putter
    async def delay(self, instance: Any, value: float) -> float:
        HW.delay_s = float(value)
        return float(value)

    @charge.getter
    async def charge(self, instance: Any) -> float:
        return HW.charge()

    @drop.putter
    async def drop(self, instance: Any, value: float) -> float:
        HW.drop_beam(float(value))
        return float(value)

    @stale.putter
    async def stale(self, instance: Any, value: int) -> int:
        HW.inject_stale(int(value))
        return int(value)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--prefix", default="FERMI:")
    parser.add_argument("--interface", default="127.0.0.1")
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args()
    if not args.verbose:
        # Beacons to a repeater that a loopback test set-up does not run would fill stderr.
        logging.getLogger("caproto").setLevel(logging.CRITICAL)
    ioc = FermiIOC(prefix=args.prefix)

    async def announce(async_lib: Any) -> None:
        print("ready", flush=True)  # the sockets are bound: clients find it on their first search

    run(ioc.pvdb, interfaces=[args.interface], startup_hook=announce)


if __name__ == "__main__":
    main()
