"""The cell PLC's Modbus register map, as data.

Holding registers (function codes 3/6/16) are written by the host; input
registers (function code 4) are written by the PLC. Addresses are 0-based
protocol addresses (add 40001 / 30001 for the "Modicon" numbers). 32-bit
values use two registers, high word first. ``scale`` converts one count to
SI (metres, m/s); unscaled registers are counts or bit fields.
See docs/protocols/plc.md.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Register:
    name: str
    table: str          # "hr" (holding, host writes) or "ir" (input, PLC writes)
    address: int
    words: int = 1      # 1 = uint16, 2 = uint32 (high word first)
    scale: float = 1.0  # SI units per count
    doc: str = ""


# Host -> PLC (holding registers)
COMMAND = Register("command", "hr", 0, doc="bit 0: belt run request (0 = halt)")
BELT_SPEED_SP = Register("belt_speed_sp", "hr", 1, scale=1e-3, doc="belt speed set-point, mm/s")
HEARTBEAT = Register("heartbeat", "hr", 2, doc="host counter, +1 every cycle (dead-man feed)")
GRIPPER_CMD = Register("gripper_cmd", "hr", 3, scale=1e-5, doc="gripper opening command, 0.01 mm")

# PLC -> host (input registers)
STATUS = Register("status", "ir", 0, doc="bit field, see STATUS_BITS")
BELT_POSITION = Register("belt_position", "ir", 1, words=2, scale=1e-4,
                         doc="belt encoder, 0.1 mm, uint32 wrapping")
CHUTE_COUNT = Register("chute_count", "ir", 3, words=2, doc="objects seen by the chute sensor")
GRIPPER_SENSOR = Register("gripper_sensor", "ir", 5, scale=1e-5,
                          doc="gripper opening sensor, 0.01 mm")
HEARTBEAT_ECHO = Register("heartbeat_echo", "ir", 6, doc="last heartbeat value the PLC saw")
BELT_SPEED = Register("belt_speed", "ir", 7, scale=1e-3, doc="belt speed actual, mm/s")
DEADMAN_MS = Register("deadman_ms", "ir", 8, scale=1e-3, doc="PLC dead-man timeout, ms")

HOLDING = (COMMAND, BELT_SPEED_SP, HEARTBEAT, GRIPPER_CMD)
INPUT = (STATUS, BELT_POSITION, CHUTE_COUNT, GRIPPER_SENSOR, HEARTBEAT_ECHO, BELT_SPEED,
         DEADMAN_MS)
HR_COUNT = 4
IR_COUNT = 9

CMD_BELT_RUN = 1 << 0

STATUS_BITS = {
    "belt_running": 1 << 0,
    "estop": 1 << 1,
    "light_curtain": 1 << 2,
    "deadman_tripped": 1 << 3,
}


def u32(words: list[int] | tuple[int, ...], offset: int) -> int:
    """The uint32 at ``words[offset:offset + 2]`` (high word first)."""
    return (int(words[offset]) << 16) | int(words[offset + 1])


def split_u32(value: int) -> list[int]:
    """``value`` mod 2**32 as [high, low] words."""
    value &= 0xFFFFFFFF
    return [value >> 16, value & 0xFFFF]
