"""What a GRBL-class controller says, parsed: status reports, codes, settings.

From gnea/grbl v1.1h ``doc/markdown/interface.md`` ("Real-time Status Reports",
error and alarm tables) and grblHAL's report format (a fourth position value;
``[AXS:n:letters]`` in ``$I``). Units stay as on the wire (mm, deg, mm/min).
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ERRORS = {
    1: "G-code words consist of a letter and a value; letter not found",
    2: "numeric value format is not valid or missing",
    3: "'$' system command not recognised or supported",
    4: "negative value for an expected positive value",
    5: "homing cycle is not enabled via settings",
    8: "'$' command only valid when idle",
    9: "G-code locked out during alarm or jog state (home or unlock first)",
    11: "max characters per line exceeded",
    15: "jog target exceeds machine travel",
    20: "unsupported or invalid G-code command",
    21: "more than one G-code command from the same modal group",
    22: "feed rate has not yet been set or is undefined",
    25: "a G-code word was repeated in the block",
    30: "G53 needs G0 or G1 motion mode",
}
REFUSALS = {5, 8, 9, 15}
ALARMS = {
    1: "hard limit triggered; position lost, re-home",
    2: "soft limit: motion target exceeds machine travel",
    3: "reset while in motion; position lost, re-home",
    4: "probe fail: not in expected initial state",
    5: "probe fail: did not contact",
    6: "homing fail: reset during homing",
    7: "homing fail: safety door opened during homing",
    8: "homing fail: could not clear limit switch",
    9: "homing fail: could not find limit switch",
}
LOST_POSITION = {1, 3, 6, 7, 8, 9}
"""Alarms after which the machine position cannot be trusted (re-home)."""
CRITICAL = {1, 2}
"""Alarms after which GRBL answers nothing until a soft reset."""
STATES = ("Idle", "Run", "Hold", "Jog", "Alarm", "Door", "Check", "Home", "Sleep", "Tool")
_NUM = r"-?\d+(?:\.\d*)?"
_VECTOR = re.compile(rf"^{_NUM}(?:,{_NUM}){{2,5}}$")


@dataclass(frozen=True)
class Status:
    """One status report, wire units: ``pos`` is MPos or WPos (``kind``)."""

    state: str
    sub: int | None
    kind: str                          # "MPos" or "WPos"
    pos: tuple[float, ...]
    wco: tuple[float, ...] | None = None
    feed: float | None = None          # mm/min


def _vector(text: str) -> tuple[float, ...] | None:
    if not _VECTOR.match(text):
        return None
    return tuple(float(v) for v in text.split(","))


def parse_status(line: str) -> Status | None:
    """``<Idle|MPos:1.000,2.000,3.000|FS:0,0|WCO:0.000,0.000,0.000>`` -> Status;
    None if malformed (truncated, unknown state, bad numbers)."""
    line = line.strip()
    if not (line.startswith("<") and line.endswith(">")):
        return None
    fields = line[1:-1].split("|")
    if len(fields) < 2:
        return None
    state, _, sub = fields[0].partition(":")
    if state not in STATES or (sub and not sub.isdigit()):
        return None
    kind, _, values = fields[1].partition(":")
    pos = _vector(values)
    if kind not in ("MPos", "WPos") or pos is None:
        return None
    wco = feed = None
    for f in fields[2:]:
        name, _, value = f.partition(":")
        if name == "WCO":
            wco = _vector(value)
            if wco is None or len(wco) != len(pos):
                return None
        elif name in ("FS", "F"):
            try:
                feed = float(value.split(",")[0])
            except ValueError:
                return None
    return Status(state, int(sub) if sub else None, kind, pos, wco, feed)


def parse_settings(lines: list[str]) -> dict[int, float]:
    """``$110=120000.000`` lines -> {110: 120000.0}; other lines are skipped."""
    out: dict[int, float] = {}
    for line in lines:
        m = re.fullmatch(r"\$(\d+)=([-+]?\d+(?:\.\d*)?)", line.strip())
        if m:
            out[int(m.group(1))] = float(m.group(2))
    return out


def parse_options(info: list[str]) -> tuple[int, int] | None:
    """(planner blocks, RX buffer bytes) from ``[OPT:VL,15,128]`` in ``$I`` (IM "$I")."""
    for line in info:
        m = re.fullmatch(r"\[OPT:[^,\]]*,(\d+),(\d+)(?:,[^\]]*)?\]", line.strip())
        if m:
            return int(m.group(1)), int(m.group(2))
    return None


def axes_of(info: list[str]) -> str | None:
    """The axis letters from a grblHAL ``[AXS:4:XYZA]`` line, None if absent (1.1h)."""
    for line in info:
        m = re.fullmatch(r"\[AXS:(\d+):([A-Z]+)\]", line.strip())
        if m:
            return m.group(2)
    return None
