"""Plot one CiA 402 profile-position move as the driver sees it on the bus.

Runs the CANopen gantry driver against the emulated drives (kinematic
stand-in world), records every TPDO of the x axis during homing-free moves
and draws position, set-point acknowledge, target reached and the
controlword's new-set-point bit over time -> docs/img/canopen-move.png.
Prints one JSON line with the handshake latencies.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import threading
import time

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from drivers.canopen import cia402
from drivers.emulators.cia402 import Cia402Gantry, DriveSettings
from drivers.emulators.standin import KinematicCell
from drivers.gantry.base import Pose
from drivers.gantry.canopen402 import Canopen402Gantry


async def run(out: str, event_timer: int) -> dict:
    world = KinematicCell()
    stop = threading.Event()
    threading.Thread(target=world.run_realtime, args=(stop,), daemon=True).start()
    emu = Cia402Gantry(world, channel="plot-move", settings=DriveSettings(event_timer=event_timer))
    emu.start()
    g = Canopen402Gantry(interface="virtual", channel="plot-move", pdo="verify")
    rows: list[tuple[float, int, int, int]] = []
    x = g.axes["x"]
    orig = g._on_status

    def spy(a, sw, pos, seq):
        orig(a, sw, pos, seq)
        if a is x:
            rows.append((time.monotonic(), sw, pos, a.cw))
    g._on_status = spy
    try:
        await g.connect()
        await g.home()
        await asyncio.sleep(0.05)
        rows.clear()
        t0 = time.monotonic()
        await g.move_to(Pose(0.6, 0.2, 0.1), speed=1.0)
        await g.move_to(Pose(0.1, 0.3, 0.2), speed=0.5)
        await asyncio.sleep(0.1)
    finally:
        await g.close()
        emu.stop()
        stop.set()
    t = [r[0] - t0 for r in rows]
    fig, (ax1, ax2) = plt.subplots(2, 1, sharex=True, figsize=(8, 5),
                                   gridspec_kw={"height_ratios": [2, 1]})
    ax1.plot(t, [r[2] * x.cfg.scale for r in rows], lw=1.5)
    ax1.set_ylabel("x position actual (m)")
    ax1.set_title("CiA 402 profile position: two moves of the x axis, TPDO by TPDO\n"
                  f"(the drives' TPDO event timer {event_timer} ms)", fontsize=10)
    bits = [("controlword bit 4: new set-point", lambda r: r[3] & cia402.CW_NEW_SET_POINT),
            ("statusword bit 12: set-point ack", lambda r: r[1] & cia402.SW_SET_POINT_ACK),
            ("statusword bit 10: target reached", lambda r: r[1] & cia402.SW_TARGET_REACHED)]
    for k, (name, f) in enumerate(bits):
        ax2.step(t, [2 * k + (0.8 if f(r) else 0) for r in rows], where="post", label=name)
    ax2.set_yticks([0.4, 2.4, 4.4], ["cw.4 new set-point", "sw.12 ack", "sw.10 reached"])
    ax2.set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    acks = [r[0] - t0 for r in rows if r[1] & cia402.SW_SET_POINT_ACK]
    return {"tpdos": len(rows), "first_ack_s": acks[0] if acks else None,
            "duration_s": t[-1] if t else 0.0}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default="docs/img/canopen-move.png")
    ap.add_argument("--event-timer", type=int, default=10,
                    help="the drives' TPDO1 event timer, ms (0: on change only)")
    args = ap.parse_args()
    print(json.dumps(asyncio.run(run(args.out, args.event_timer))))
