"""CANopen gantry figures: SDO round trip, connect, move overhead, straight-line
quality, for the drives in this process (virtual bus) and in their own
processes (relay bus), with the drives' TPDO on a 10 ms timer or on change.

Prints one JSON line per setting. Against the emulators on this machine;
the numbers say what the software adds, not what a real bus does.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import statistics
import sys
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))

from test_drv_canopen402 import AXES, SCALES, START, Sampler, line_metrics

from drivers.emulators.cia402 import Cia402Gantry, DriveSettings
from drivers.emulators.cia402_process import DriveProcesses
from drivers.emulators.standin import KinematicCell
from drivers.gantry.base import Pose
from drivers.gantry.canopen402 import AxisConfig, Canopen402Gantry


async def measure(where: str, event_timer: float, moves: int) -> dict:
    cell = KinematicCell()
    cell.gantry.position.update(START)
    stop = threading.Event()
    threading.Thread(target=cell.run_realtime, args=(stop,), daemon=True).start()
    if where == "processes":
        drives = DriveProcesses(cell).start()
        bus = {"interface": drives.interface, "channel": drives.channel}
    else:
        drives = Cia402Gantry(cell, channel="bench-canopen", settings=DriveSettings())
        drives.start()
        bus = {"interface": "virtual", "channel": "bench-canopen"}
    axes = {ax: AxisConfig(k + 1, SCALES[ax], homing_method=37, home_offset=START[ax])
            for k, ax in enumerate(AXES)}
    g = Canopen402Gantry(axes=axes, sdo_timeout=0.3, tpdo_event_timer=event_timer,
                         drive_heartbeat=0.1, lost_max=0.5, **bus)
    try:
        t0 = time.monotonic()
        await g.connect()
        connect = time.monotonic() - t0
        await g.home()
        sdo = []
        for _ in range(50):
            t = time.monotonic()
            await g._read(g.axes["x"], 0x6041)
            sdo.append(time.monotonic() - t)
        spreads, devs, overhead = [], [], []
        targets = [Pose(1.2, 0.7, 0.45, -0.4), Pose(0.4, 0.2, 0.1, 0.5)]
        for k in range(moves):
            with cell.lock:
                start = dict(cell.gantry.position)
            target = targets[k % 2]
            with Sampler(cell) as s:
                t = time.monotonic()
                await g.move_to(target, speed=0.8, timeout=10)
                took = time.monotonic() - t
            end = dict(zip(AXES, target.as_tuple(), strict=True))
            spread, dev = line_metrics(s.rows, start, end)
            spreads.append(spread)
            devs.append(dev)
            first = next(t for t, p in s.rows if p != start)
            last = next(t for t, p in s.rows if near(p, end))
            overhead.append(took - (last - first))   # what the driver adds to the motion
        return {"where": where, "event_timer_ms": event_timer * 1e3, "connect_s": round(
            connect, 3), "sdo_round_trip_ms_median": round(statistics.median(sdo) * 1e3, 2),
            "move_overhead_ms_median": round(statistics.median(overhead) * 1e3, 1),
            "arrival_spread_ms_max": round(max(spreads) * 1e3, 1),
            "path_deviation_mm_max": round(max(devs) * 1e3, 2), "moves": moves}
    finally:
        await g.close()
        drives.stop()
        stop.set()


def near(p: dict[str, float], end: dict[str, float]) -> bool:
    """Every axis within 0.1 mm (rad/1e4) of ``end``."""
    return all(abs(p[ax] - v) <= 1e-4 for ax, v in end.items())


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--moves", type=int, default=6)
    args = ap.parse_args()
    for where in ("in-process", "processes"):
        for et in (0.01, 0.0):
            print(json.dumps(asyncio.run(measure(where, et, args.moves))), flush=True)
