"""How fast do the wire drivers notice a silent device? (against the emulators)

For each run: connect, let the link settle, silence the device, time until
the driver declares the fault (CANopen: heartbeat consumer; GRBL: status
poll at GRBL's recommended <= 5 Hz, so its limit is 0.5 s; Modbus: the
exchange timeout of a status read). Prints a table and one JSON line of
medians and maxima (ms). The target is < 200 ms (GRBL: < 600 ms).

    python tools/bench_drivers.py --runs 5
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import threading
import time

from drivers.emulators.cia402 import Cia402Gantry
from drivers.emulators.grbl import GrblEmulator
from drivers.emulators.modbus_plc import ModbusPlcEmulator
from drivers.emulators.standin import KinematicCell
from drivers.errors import DeviceLost
from drivers.gantry.canopen402 import Canopen402Gantry
from drivers.gantry.grbl import GrblGantry
from drivers.health import HealthState
from drivers.plc.modbus import ModbusPlc


async def _until_fault(dev) -> float:
    t0 = time.monotonic()
    while dev.health().state is not HealthState.FAULT:
        await asyncio.sleep(0.002)
    return time.monotonic() - t0


async def canopen(world, i: int) -> float:
    emu = Cia402Gantry(world, channel=f"bench-{i}")
    emu.start()
    g = Canopen402Gantry(interface="virtual", channel=f"bench-{i}")
    try:
        await g.connect()
        await asyncio.sleep(0.2)
        emu.silence("z")
        return await _until_fault(g)
    finally:
        await g.close()
        emu.stop()


async def grbl(world, i: int) -> float:
    emu = GrblEmulator(world, boot_delay=0.2)            # stock 1.1h: 3 axes
    emu.start()
    g = GrblGantry(emu.port, axes="xyz")
    try:
        await g.connect()
        await asyncio.sleep(0.2)
        emu.silent = True
        return await _until_fault(g)
    finally:
        await g.close()
        emu.stop()


async def modbus(world, i: int) -> float:
    emu = ModbusPlcEmulator(world)
    emu.start()
    plc = ModbusPlc("127.0.0.1", emu.port)
    try:
        await plc.connect()
        emu.silent = True
        t0 = time.monotonic()
        try:
            await plc.status()
        except DeviceLost:
            pass
        return time.monotonic() - t0
    finally:
        await plc.close()
        emu.stop()


async def main(runs: int) -> None:
    world = KinematicCell()
    stop = threading.Event()
    threading.Thread(target=world.run_realtime, args=(stop,), daemon=True).start()
    res: dict[str, list[float]] = {"canopen": [], "grbl": [], "modbus": []}
    try:
        for i in range(runs):
            res["canopen"].append(await canopen(world, i))
            res["grbl"].append(await grbl(world, i))
            res["modbus"].append(await modbus(world, i))
    finally:
        stop.set()
    print(f"{'driver':<10}{'median ms':>12}{'max ms':>10}{'runs':>6}")
    out = {}
    for k, v in res.items():
        med, mx = 1e3 * statistics.median(v), 1e3 * max(v)
        print(f"{k:<10}{med:>12.1f}{mx:>10.1f}{len(v):>6}")
        out[f"{k}_silence_to_fault_ms_median"] = round(med, 1)
        out[f"{k}_silence_to_fault_ms_max"] = round(mx, 1)
    print(json.dumps(out))


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=5)
    asyncio.run(main(ap.parse_args().runs))
