"""What distinguishes the two GRBL-class controllers the emulator models, and their settings.

Sources (read, not copied): gnea/grbl v1.1h ``doc/markdown/settings.md`` (the
``$`` settings), ``grbl/grbl.h`` (version ``1.1h``, build ``20190830``),
``grbl/report.c`` (banner ``report_init_message``, ``report_build_info``),
``grbl/serial.h`` (``RX_BUFFER_SIZE`` 128), ``grbl/planner.h`` (16 blocks, 15
usable), ``grbl/config.h`` (``HOMING_CYCLE_0`` = Z, ``HOMING_CYCLE_1`` = X|Y,
``HOMING_INIT_LOCK``); grblHAL core ``report.c`` (banner ``GrblHAL 1.1f
['$' or '$HELP' for help]``, ``[AXS:n:letters]`` in ``$I``), ``settings.h``
(``$22`` a flag mask: bit 0 enable, bit 2 init lock, bit 3 force set origin;
``$44``-``$47`` homing cycles; ``$10`` bit 12 status reports while homing),
``stream.h`` (``RX_BUFFER_SIZE`` 1024), ``config.h`` (defaults).

Settings are a mapping ``$number -> value``. Units as on the wire: mm, mm/min,
mm/s^2 (the A axis: degrees). Defaults are the firmware's factory defaults
except where the cell sets its machine: rates and accelerations from the
daemon's ``MotionLimits``, travel and homing from the cell's layout
(``cell_settings``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from drivers.gantry.base import MotionLimits

DEG = 180.0 / math.pi


@dataclass(frozen=True)
class Firmware:
    """One controller build: banner, axes, buffers."""

    name: str
    banner: str
    version: str            # [VER:...] of $I
    axes: tuple[str, ...]   # world axes in wire order
    letters: str            # G-code axis words, same order
    rx_buffer: int          # bytes the serial RX ring holds
    planner_blocks: int     # usable planner blocks (Bf: first value when empty)
    hal: bool               # grblHAL-class behaviour (see module docstring)

    @property
    def n_axes(self) -> int:
        return len(self.axes)


GRBL_11H = Firmware(
    name="grbl", banner="Grbl 1.1h ['$' for help]", version="1.1h.20190830",
    axes=("x", "y", "z"), letters="XYZ", rx_buffer=128, planner_blocks=15, hal=False)
"""Stock Grbl 1.1h on an ATmega328p (Arduino Uno): 3 axes."""

GRBLHAL_4AXIS = Firmware(
    name="grblhal", banner="GrblHAL 1.1f ['$' or '$HELP' for help]", version="1.1f.20260817",
    axes=("x", "y", "z", "yaw"), letters="XYZA", rx_buffer=1024, planner_blocks=35, hal=True)
"""A grblHAL build with N_AXIS = 4 (XYZA)."""

FIRMWARES = {f.name: f for f in (GRBL_11H, GRBLHAL_4AXIS)}

# grblHAL $22 flag bits (settings.h homing_settings_flags_t)
HOMING_ENABLE, HOMING_INIT_LOCK, HOMING_FORCE_ORIGIN = 1, 4, 8
# $10 bits: 1.1h settings.h BITFLAG_RT_STATUS_*; grblHAL reportmask_t
REPORT_MPOS, REPORT_BUFFER, REPORT_WHEN_HOMING = 1, 2, 1 << 12


def factory_settings(fw: Firmware) -> dict[int, float]:
    """The factory defaults (grbl defaults.h DEFAULTS_GENERIC; grblHAL config.h)."""
    s: dict[int, float] = {
        0: 10, 1: 25, 2: 0, 3: 0, 4: 0, 5: 0, 6: 0, 10: 1, 11: 0.010, 12: 0.002, 13: 0,
        20: 0, 21: 0, 22: 0, 23: 0, 24: 25.0, 25: 500.0, 26: 250, 27: 1.0,
        30: 1000, 31: 0, 32: 0,
    }
    for i in range(fw.n_axes):
        s[100 + i] = 250.0
        s[110 + i] = 500.0
        s[120 + i] = 10.0
        s[130 + i] = 200.0
    if fw.hal:
        s[10] = 511          # grblHAL: MPos, Bf, Ln, FS, Pn, WCO, Ov, probe, sync on WCO
        s.update({44: 4, 45: 3, 46: 0, 47: 0})   # Z, then X and Y; A in no cycle
    return s


def cell_settings(fw: Firmware, limits: MotionLimits | None = None) -> dict[int, float]:
    """Factory defaults plus the cell's machine: homing on (with the power-up
    lock), soft limits on, rates and accelerations from ``limits``, travel
    1900 x 1600 x 800 mm (+ 360 deg), X (and A) homing toward machine -
    (``$23`` bits 0 and 3), homing at 30 m/min seek, 3 m/min locate, 25 ms
    debounce, 2 mm pull-off."""
    lim = limits or MotionLimits()
    s = factory_settings(fw)
    s.update({20: 1, 22: (HOMING_ENABLE | HOMING_INIT_LOCK) if fw.hal else 1,
              23: 9 if fw.hal else 1, 24: 3000.0, 25: 30000.0, 26: 25, 27: 2.0})
    per_axis = {"x": (lim.v_xy, lim.a_xy, 1000.0, 1900.0),
                "y": (lim.v_xy, lim.a_xy, 1000.0, 1600.0),
                "z": (lim.v_z, lim.a_z, 1000.0, 800.0),
                "yaw": (lim.v_yaw, lim.a_yaw, DEG, 360.0)}
    for i, ax in enumerate(fw.axes):
        v, a, scale, travel = per_axis[ax]
        s[110 + i] = round(v * scale * 60.0, 3)
        s[120 + i] = round(a * scale, 3)
        s[130 + i] = travel
    if fw.hal:
        s[47] = 8            # home A in its own cycle
    return s


def format_value(v: float) -> str:
    """A setting as GRBL prints it: integers plain, others with 3 decimals."""
    return str(int(v)) if float(v).is_integer() else f"{v:.3f}"
