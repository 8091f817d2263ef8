"""The part of GRBL's G-code parser the emulator models (gnea/grbl v1.1h ``grbl/gcode.c``,
``grbl/protocol.c``; error codes as in ``doc/markdown/interface.md`` "Grbl Response
Messages").

A line reaches ``parse`` as GRBL's main loop leaves it (``protocol.c``): spaces,
control characters and comments removed, letters upper case. Modelled: G0, G1
(feed ``F`` in mm/min, modal), G4 ``P`` (dwell, s), G53 (machine coordinates,
non-modal; needs G0/G1, error:30), G90/G91, G20/G21, G17, G94, G54 (the only work
system), ``N`` line numbers; jog lines (``$J=``, ``jog=True``: only G20/G21,
G90/G91, G53, axis words and a required ``F``). Not modelled (answered
error:20, where GRBL would run them): arcs G2/G3, probing G38.x, G10/G28/G30/G92,
G43.1, other work systems, every M code, S, T and the arc words I/J/K/R.
"""

from __future__ import annotations

from dataclasses import dataclass, field

# interface.md error codes used here
EXPECTED_LETTER, BAD_NUMBER, NEGATIVE_VALUE = 1, 2, 4
INVALID_JOG = 16
UNSUPPORTED, MODAL_GROUP, UNDEFINED_FEED, NOT_INTEGER = 20, 21, 22, 23
WORD_REPEATED, NO_AXIS_WORDS, VALUE_MISSING, G53_MOTION = 25, 26, 28, 30

_NUMBER = set("0123456789.+-")


@dataclass
class Modal:
    """The parser's modal state (``gc_state``), reset by a soft reset (``gc_init``)."""

    motion: int = 0          # 0 = G0, 1 = G1
    absolute: bool = True    # G90
    inches: bool = False     # G20
    feed: float = 0.0        # mm/min


@dataclass
class Block:
    """One parsed line: what to do (``kind``: "none", "move", "dwell")."""

    kind: str = "none"
    motion: int = 0
    axes: dict[str, float] = field(default_factory=dict)   # letter -> value, mm (deg)
    absolute: bool = True
    machine: bool = False    # G53
    feed: float = 0.0        # mm/min for G1 and jogs
    dwell: float = 0.0       # s


def _words(line: str) -> list[tuple[str, float, str]] | int:
    """``G1X10.5`` -> [("G", 1.0, "1"), ("X", 10.5, "10.5")] or an error code."""
    out = []
    i = 0
    while i < len(line):
        letter = line[i]
        if not "A" <= letter <= "Z":
            return EXPECTED_LETTER
        j = i + 1
        while j < len(line) and line[j] in _NUMBER:
            j += 1
        text = line[i + 1:j]
        try:
            value = float(text)
        except ValueError:
            return BAD_NUMBER
        out.append((letter, value, text))
        i = j
    return out


def parse(line: str, modal: Modal, letters: str, jog: bool = False) -> Block | int:
    """Parse one line against ``modal`` (updated only on success); ``letters``
    are the controller's axis words. Returns a Block or an error code."""
    words = _words(line)
    if isinstance(words, int):
        return words
    groups: set[str] = set()
    seen: set[str] = set()
    new = Modal(modal.motion, modal.absolute, modal.inches, modal.feed)
    motion: int | None = None
    dwell = machine = False
    axes: dict[str, float] = {}
    values: dict[str, float] = {}
    for letter, value, text in words:
        if letter == "G":
            if "." in text and not float(value).is_integer():
                return NOT_INTEGER
            code = int(value)
            group = {0: "motion", 1: "motion", 4: "nonmodal", 53: "nonmodal", 90: "distance",
                     91: "distance", 20: "units", 21: "units", 17: "plane", 94: "feedmode",
                     54: "wcs"}.get(code)
            if group is None:
                return UNSUPPORTED
            if jog and code not in (20, 21, 90, 91, 53):
                return INVALID_JOG
            if group in groups:
                return MODAL_GROUP
            groups.add(group)
            if code in (0, 1):
                motion = code
            elif code == 4:
                dwell = True
            elif code == 53:
                machine = True
            elif code in (90, 91):
                new.absolute = code == 90
            elif code in (20, 21):
                new.inches = code == 20
            continue
        if letter in seen:
            return WORD_REPEATED
        seen.add(letter)
        if letter in letters:
            axes[letter] = value
        elif letter in "FPN":
            if value < 0:
                return NEGATIVE_VALUE
            values[letter] = value
        else:
            return UNSUPPORTED
    scale = 25.4 if new.inches else 1.0
    axes = {k: v * scale for k, v in axes.items()}
    if jog:
        if "F" not in values:
            return UNDEFINED_FEED
        if not axes:
            return NO_AXIS_WORDS
        return Block("move", 1, axes, new.absolute or machine, machine, values["F"] * scale)
    if "F" in values:
        new.feed = values["F"] * scale
    if motion is not None:
        new.motion = motion
    if dwell:
        if "P" not in values:
            return VALUE_MISSING
        modal.__dict__.update(new.__dict__)
        return Block("dwell", dwell=values["P"])
    if machine and new.motion not in (0, 1):
        return G53_MOTION
    if not axes:
        modal.__dict__.update(new.__dict__)
        return Block()
    if new.motion == 1 and new.feed <= 0.0:
        return UNDEFINED_FEED
    modal.__dict__.update(new.__dict__)
    return Block("move", new.motion, axes, new.absolute or machine, machine, new.feed)
