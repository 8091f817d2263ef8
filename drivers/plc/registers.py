"""The cell PLC's Modbus register map, version 2, as data.

Holding registers (function codes 3/6/16) are written by the host; input
registers (function code 4) are written by the PLC. Addresses are 0-based
protocol addresses (add 40001 / 30001 for the "Modicon" numbers). 32-bit
values use two registers, high word first. ``scale`` converts one count to
SI (metres, m/s, s); unscaled registers are counts, codes or bit fields.
The PLC program sees register *values* once per scan, never writes: see
docs/protocols/plc.md for what it must do with them.
"""

from __future__ import annotations

from dataclasses import dataclass

MAP_VERSION = 2
"""The map this module describes; the PLC reports its own in ``MAP_VERSION_IR``."""


@dataclass(frozen=True)
class Register:
    name: str
    table: str          # "hr" (holding, host writes) or "ir" (input, PLC writes)
    address: int
    words: int = 1      # 1 = uint16, 2 = uint32 (high word first)
    scale: float = 1.0  # SI units per count
    doc: str = ""


# Host -> PLC (holding registers)
COMMAND = Register("command", "hr", 0, doc="bit 0: run enable (0 = halt within one scan)")
BELT_SPEED_SP = Register("belt_speed_sp", "hr", 1, scale=1e-3, doc="belt speed set-point, mm/s")
HEARTBEAT = Register("heartbeat", "hr", 2, doc="host counter, +1 every cycle (dead-man feed)")
GRIPPER_CMD = Register("gripper_cmd", "hr", 3, scale=1e-5, doc="gripper opening command, 0.01 mm")
RUN_REQUEST = Register("run_request", "hr", 4,
                       doc="run-request counter: a new value is one request to latch the run")

# PLC -> host (input registers)
STATUS = Register("status", "ir", 0, doc="bit field, see STATUS_BITS")
BELT_POSITION = Register("belt_position", "ir", 1, words=2, scale=1e-4,
                         doc="belt encoder, 0.1 mm, uint32 wrapping")
CHUTE_COUNT = Register("chute_count", "ir", 3, words=2, doc="objects seen by the chute sensor")
GRIPPER_SENSOR = Register("gripper_sensor", "ir", 5, scale=1e-5,
                          doc="gripper opening sensor, 0.01 mm")
HEARTBEAT_ECHO = Register("heartbeat_echo", "ir", 6, doc="heartbeat value the PLC saw last scan")
BELT_SPEED = Register("belt_speed", "ir", 7, scale=1e-3, doc="belt speed actual, mm/s")
DEADMAN_MS = Register("deadman_ms", "ir", 8, scale=1e-3, doc="PLC dead-man timeout, ms")
RUN_REQUEST_ACK = Register("run_request_ack", "ir", 9,
                           doc="the last run_request value the PLC evaluated")
RUN_RESULT = Register("run_result", "ir", 10, doc="outcome of that request, see RUN_RESULTS")
HALT_CAUSE = Register("halt_cause", "ir", 11, doc="why the run latch last dropped, HALT_CAUSES")
SCAN_MS = Register("scan_ms", "ir", 12, scale=1e-3, doc="the PLC's scan cycle, ms")
MAP_VERSION_IR = Register("map_version", "ir", 13, doc="register map version (2)")

HOLDING = (COMMAND, BELT_SPEED_SP, HEARTBEAT, GRIPPER_CMD, RUN_REQUEST)
INPUT = (STATUS, BELT_POSITION, CHUTE_COUNT, GRIPPER_SENSOR, HEARTBEAT_ECHO, BELT_SPEED,
         DEADMAN_MS, RUN_REQUEST_ACK, RUN_RESULT, HALT_CAUSE, SCAN_MS, MAP_VERSION_IR)
HR_COUNT = 5
IR_COUNT = 14

CMD_RUN = 1 << 0

STATUS_BITS = {
    "belt_running": 1 << 0,     # the run latch is set
    "estop": 1 << 1,
    "light_curtain": 1 << 2,    # open
    "deadman_tripped": 1 << 3,  # heartbeat unchanged for deadman_ms (clears when it changes)
}

# run_result codes (input register 10)
RESULT_NONE = 0
RESULT_LATCHED = 1
REFUSED_ESTOP = 2
REFUSED_LIGHT_CURTAIN = 3
REFUSED_DEADMAN = 4
REFUSED_RUN_BIT = 5
REFUSED_SETPOINT = 6
RUN_RESULTS = {
    RESULT_NONE: "no request evaluated yet",
    RESULT_LATCHED: "latched",
    REFUSED_ESTOP: "e-stop active",
    REFUSED_LIGHT_CURTAIN: "light curtain open",
    REFUSED_DEADMAN: "dead-man tripped (heartbeat stale)",
    REFUSED_RUN_BIT: "run enable bit clear",
    REFUSED_SETPOINT: "speed set-point beyond the belt drive",
}

# halt_cause codes (input register 11); the interlocks share run_result's numbers
HALT_NONE = 0
HALT_HOST = 1
HALT_CAUSES = {
    HALT_NONE: "never halted since power-up",
    HALT_HOST: "host cleared the run enable bit",
    REFUSED_ESTOP: "e-stop",
    REFUSED_LIGHT_CURTAIN: "light curtain",
    REFUSED_DEADMAN: "dead-man (heartbeat stale)",
    REFUSED_SETPOINT: "speed set-point beyond the belt drive",
}


def u32(words: list[int] | tuple[int, ...], offset: int) -> int:
    """The uint32 at ``words[offset:offset + 2]`` (high word first)."""
    return (int(words[offset]) << 16) | int(words[offset + 1])


def split_u32(value: int) -> list[int]:
    """``value`` mod 2**32 as [high, low] words."""
    value &= 0xFFFFFFFF
    return [value >> 16, value & 0xFFFF]
