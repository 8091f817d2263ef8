"""CiA 402 (drives and motion control) words: controlword, statusword, states.

From CiA 402-2 / IEC 61800-7-201 ("Device control": the state machine,
controlword 0x6040, statusword 0x6041; "Profile position mode"; "Homing
mode"). The PDO layout both sides use (the EDS defaults, see drivers/eds):
RPDO1 = controlword (0x6040, u16) + target position (0x607A, i32);
TPDO1 = statusword (0x6041, u16) + position actual (0x6064, i32).
"""

from __future__ import annotations

import struct

PDO = struct.Struct("<Hi")
RPDO1_MAP = (0x60400010, 0x607A0020)
TPDO1_MAP = (0x60410010, 0x60640020)
DEVICE_PROFILE = 402

# Modes of operation (0x6060) and their bits in 0x6502 "supported drive modes"
MODE_PROFILE_POSITION = 1
MODE_PROFILE_VELOCITY = 3
MODE_HOMING = 6
MODE_CSP = 8
MODE_BITS = {1: 0, 2: 1, 3: 2, 4: 3, 6: 5, 7: 6, 8: 7, 9: 8, 10: 9}

# Homing methods (0x6098): 19/20 home switch on the positive side, no index
# pulse; 35 (obsolete number) and 37: the current position is home
HOMING_CURRENT_POSITION = (35, 37)
HOMING_SWITCH = (19, 20)

# Controlword bits and commands
CW_SWITCH_ON = 1 << 0
CW_ENABLE_VOLTAGE = 1 << 1
CW_QUICK_STOP = 1 << 2          # active low: 0 = quick stop
CW_ENABLE_OPERATION = 1 << 3
CW_NEW_SET_POINT = 1 << 4       # pp: new set-point; homing: start homing
CW_CHANGE_IMMEDIATELY = 1 << 5
CW_RELATIVE = 1 << 6
CW_FAULT_RESET = 1 << 7
CW_HALT = 1 << 8
CW_CHANGE_ON_SET_POINT = 1 << 9  # pp, with bit 5 = 0: pass the target, go on to the next

SHUTDOWN = 0x0006
SWITCH_ON = 0x0007
ENABLE_OPERATION = 0x000F
DISABLE_VOLTAGE = 0x0000
QUICK_STOP = 0x0002
FAULT_RESET = 0x0080

# Statusword bits
SW_READY_TO_SWITCH_ON = 1 << 0
SW_SWITCHED_ON = 1 << 1
SW_OPERATION_ENABLED = 1 << 2
SW_FAULT = 1 << 3
SW_VOLTAGE_ENABLED = 1 << 4
SW_QUICK_STOP = 1 << 5          # active low: 0 = quick stop active
SW_SWITCH_ON_DISABLED = 1 << 6
SW_WARNING = 1 << 7
SW_REMOTE = 1 << 9
SW_TARGET_REACHED = 1 << 10
SW_SET_POINT_ACK = 1 << 12      # homing mode: homing attained
SW_FOLLOWING_ERROR = 1 << 13    # homing mode: homing error
SW_HOMING_ATTAINED = SW_SET_POINT_ACK
SW_HOMING_ERROR = SW_FOLLOWING_ERROR

# States and their statusword patterns (mask, value)
NOT_READY = "not ready to switch on"
SWITCH_ON_DISABLED = "switch on disabled"
READY_TO_SWITCH_ON = "ready to switch on"
SWITCHED_ON = "switched on"
OPERATION_ENABLED = "operation enabled"
QUICK_STOP_ACTIVE = "quick stop active"
FAULT_REACTION_ACTIVE = "fault reaction active"
FAULT = "fault"

_PATTERNS = (
    (0x4F, 0x00, NOT_READY),
    (0x4F, 0x40, SWITCH_ON_DISABLED),
    (0x6F, 0x21, READY_TO_SWITCH_ON),
    (0x6F, 0x23, SWITCHED_ON),
    (0x6F, 0x27, OPERATION_ENABLED),
    (0x6F, 0x07, QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, FAULT),
)

STATUS_OF_STATE = {
    NOT_READY: 0x00, SWITCH_ON_DISABLED: 0x40, READY_TO_SWITCH_ON: 0x21, SWITCHED_ON: 0x23,
    OPERATION_ENABLED: 0x27, QUICK_STOP_ACTIVE: 0x07, FAULT_REACTION_ACTIVE: 0x0F, FAULT: 0x08,
}


def state_of(statusword: int) -> str:
    """The CiA 402 state a statusword shows."""
    for mask, value, name in _PATTERNS:
        if statusword & mask == value:
            return name
    return NOT_READY


def next_state(state: str, cw: int, cw_prev: int) -> str:
    """The drive's state after controlword ``cw`` (device side of the state machine)."""
    if state in (FAULT, FAULT_REACTION_ACTIVE):
        if state == FAULT and cw & CW_FAULT_RESET and not cw_prev & CW_FAULT_RESET:
            return SWITCH_ON_DISABLED
        return state
    if not cw & CW_ENABLE_VOLTAGE:
        return SWITCH_ON_DISABLED
    quick = not cw & CW_QUICK_STOP
    if state == OPERATION_ENABLED and quick:
        return QUICK_STOP_ACTIVE
    if state == QUICK_STOP_ACTIVE:
        return QUICK_STOP_ACTIVE if quick else state
    if quick:
        return SWITCH_ON_DISABLED
    low = cw & 0x0F
    if low == 0x06:
        return READY_TO_SWITCH_ON
    if low == 0x07:
        return SWITCHED_ON if state != SWITCH_ON_DISABLED else state
    if low == 0x0F:
        if state in (SWITCHED_ON, OPERATION_ENABLED):
            return OPERATION_ENABLED
        if state == READY_TO_SWITCH_ON:     # 402 allows 3+4 in one step
            return OPERATION_ENABLED
    return state


# EMCY error codes this project raises and understands (CiA 301 / 402)
EMCY_TEXT = {
    0x0000: "error reset / no error",
    0x1000: "generic error",
    0x2310: "continuous over-current",
    0x3210: "DC link over-voltage",
    0x4310: "drive over-temperature",
    0x5441: "enable input off (safe torque off)",
    0x7305: "incremental encoder fault",
    0x8130: "heartbeat / life guard error (host silent)",
    0x8611: "following error",
    0xFF00: "manufacturer specific",
}


def emcy_text(code: int) -> str:
    return EMCY_TEXT.get(code, EMCY_TEXT.get(code & 0xFF00, "unknown error"))
