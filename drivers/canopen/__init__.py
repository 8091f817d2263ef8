"""Shared CANopen bits: CiA 402 state machine words, EDS paths, bus set-up.

Used by the CANopen gantry and gripper drivers and by their emulators, so
both sides read the same object dictionaries and the same bit layouts.
"""

from __future__ import annotations

from pathlib import Path

EDS_DIR = Path(__file__).resolve().parent.parent / "eds"
AXIS_EDS = EDS_DIR / "cia402_axis.eds"
IO_EDS = EDS_DIR / "cia401_io.eds"

# Function codes (COB-ID = base + node id)
EMCY = 0x080
SYNC = 0x080
TPDO1 = 0x180
RPDO1 = 0x200
HEARTBEAT = 0x700

NMT_OPERATIONAL = 0x05
NMT_PRE_OPERATIONAL = 0x7F
NMT_BOOTUP = 0x00
