"""Predicted timing of a path streamed to a GRBL-class controller (pure; wire units).

A model of GRBL 1.1's look-ahead (gnea/grbl ``grbl/planner.c``: ``plan_buffer_line``
junction speeds from the junction deviation ``$11``, maximum entry speeds, the
reverse and forward passes of ``planner_recalculate``; ``stepper.c``: a trapezoid
per block) over the whole path at once, started from rest: the arrival time at
each waypoint as the controller runs it when the path is in its planner before
the first block ends. It ignores the host's and the serial line's latency, the
stepper's segment buffer and a path longer than the planner (the controller then
plans over fewer blocks and may be slower): a prediction, not a bound.
Units: mm (deg), mm/min feeds, mm/s^2 accelerations, s.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

REVERSAL_COS = 0.999999


def _limit(limits: Sequence[float], unit: Sequence[float]) -> float:
    return min((lim / abs(u) for lim, u in zip(limits, unit, strict=True) if u), default=0.0)


def _block_time(length: float, v0: float, v1: float, vn: float, a: float) -> float:
    """Time (s) of a trapezoid over ``length`` from v0 to v1, cruise at most vn."""
    vp = min(vn, math.sqrt(max(0.0, 0.5 * (v0 * v0 + v1 * v1) + a * length)))
    vp = max(vp, v0, v1)
    d_acc = (vp * vp - v0 * v0) / (2.0 * a)
    d_dec = (vp * vp - v1 * v1) / (2.0 * a)
    cruise = max(0.0, length - d_acc - d_dec)
    return (vp - v0) / a + (vp - v1) / a + (cruise / vp if vp > 0 else 0.0)


def predict(start: Sequence[float], targets: Sequence[Sequence[float]],
            feeds: Sequence[float], stops: Sequence[bool], rates: Sequence[float],
            accels: Sequence[float], deviation: float, dwell: float = 0.0) -> list[float]:
    """Arrival times (s after the first block starts) at each of ``targets``.

    ``feeds`` mm/min per line; ``stops[i]``: the controller is made to stop at
    target i (a dwell of ``dwell`` s follows it); ``rates`` mm/min and ``accels``
    mm/s^2 per axis ($11x, $12x); ``deviation`` mm ($11)."""
    rates_s = [r / 60.0 for r in rates]
    blocks: list[list[float] | None] = []      # [length, accel, nominal, max_entry_sqr]
    prev_unit: list[float] | None = None
    prev_nominal = 0.0
    here = list(start)
    for k, (tgt, feed) in enumerate(zip(targets, feeds, strict=True)):
        delta = [t - h for t, h in zip(tgt, here, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        here = list(tgt)
        if length < 1e-9:
            blocks.append(None)
            continue
        unit = [d / length for d in delta]
        accel, nominal = _limit(accels, unit), min(feed / 60.0, _limit(rates_s, unit))
        if prev_unit is None or (k > 0 and stops[k - 1]):
            junction = 0.0                     # from rest: an empty planner
        else:
            cos = -sum(p * u for p, u in zip(prev_unit, unit, strict=True))
            if cos > REVERSAL_COS:
                junction = 0.0
            elif cos < -REVERSAL_COS:
                junction = math.inf
            else:
                ju = [u - p for u, p in zip(unit, prev_unit, strict=True)]
                n = math.sqrt(sum(v * v for v in ju))
                s = math.sqrt(0.5 * (1.0 - cos))
                junction = _limit(accels, [v / n for v in ju]) * deviation * s / (1.0 - s)
        blocks.append([length, accel, nominal, min(junction, nominal ** 2, prev_nominal ** 2)])
        prev_unit, prev_nominal = unit, nominal
    real = [b for b in blocks if b is not None]
    entry = [0.0] * (len(real) + 1)            # entry[i]: into real block i; [-1] the end
    for i in range(len(real) - 1, -1, -1):
        length, a, _, max_entry = real[i]
        entry[i] = min(max_entry, entry[i + 1] + 2.0 * a * length)
    for i in range(len(real)):
        length, a, _, _ = real[i]
        entry[i + 1] = min(entry[i + 1], entry[i] + 2.0 * a * length)
    out, t, i = [], 0.0, 0
    for k, b in enumerate(blocks):
        if b is not None:
            length, a, nominal, _ = b
            t += _block_time(length, math.sqrt(entry[i]), math.sqrt(entry[i + 1]), nominal, a)
            i += 1
        out.append(t)
        if stops[k]:
            t += dwell
    return out


def _on_segment(p: Sequence[float], a: Sequence[float], b: Sequence[float],
                tol: Sequence[float]) -> bool:
    """``p`` within tolerance of the segment a-b (each axis scaled by its ``tol``)."""
    pn = [v / t for v, t in zip(p, tol, strict=True)]
    an = [v / t for v, t in zip(a, tol, strict=True)]
    d = [(y - x) / t for x, y, t in zip(a, b, tol, strict=True)]
    dd = sum(v * v for v in d)
    w = [x - y for x, y in zip(pn, an, strict=True)]
    s = 0.0 if dd == 0.0 else min(1.0, max(0.0, sum(x * y for x, y in zip(w, d, strict=True))
                                               / dd))
    return sum((x - s * y) ** 2 for x, y in zip(w, d, strict=True)) <= 1.0


def passed(pos: Sequence[float], start: Sequence[float], targets: Sequence[Sequence[float]],
           cursor: int, tol: Sequence[float]) -> int:
    """How many of ``targets`` the machine at ``pos`` has certainly reached, given
    ``cursor`` already reached: GRBL runs the straight lines between them exactly
    (it slows at a junction, it does not round it), so target k is reached when
    ``pos`` is at it, or on a later line and off line k. Where lines overlap (a
    reversal) this answers late, never early. The last target is not decided
    here (the controller's own synchronisation says when it is done)."""
    n = len(targets)
    k = cursor
    while k < n - 1:
        a = start if k == 0 else targets[k - 1]
        if _on_segment(pos, targets[k], targets[k], tol):
            k += 1
            continue
        later = next((j for j in range(k + 1, n)
                      if _on_segment(pos, targets[j - 1], targets[j], tol)), None)
        if later is None or _on_segment(pos, a, targets[k], tol):
            break
        k = later
    return k
