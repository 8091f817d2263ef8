"""GRBL 1.1's look-ahead planner and its execution, as the emulator runs them.

Written from gnea/grbl v1.1h (read, never copied):

- ``grbl/planner.c`` ``plan_buffer_line``: a block is a straight line in machine
  space; its acceleration and rapid rate are the largest no axis exceeds along its
  direction (``limit_value_by_axis_maximum`` over ``$12x`` / ``$11x``); a zero-length
  line makes no block. Entry to a block is from rest when the planner is empty;
  otherwise the junction's maximum speed comes from the junction deviation ``$11``
  (mm) by the centripetal approximation ``v^2 = a_j * $11 * s / (1 - s)`` with
  ``s = sin(theta / 2)`` and ``a_j`` the acceleration along the change of direction;
  a reversal (cos > 0.999999) gets ``MINIMUM_JUNCTION_SPEED`` (0, ``config.h``), a
  straight continuation no limit. The note there: ``$11`` = 0 runs exact stop (G61.1)
  at every corner. ``plan_compute_profile_parameters``: the maximum entry speed is
  also at most the nominal speed of both blocks.
- ``planner_recalculate``: a reverse pass from the newest block, planned to end at
  rest, then a forward pass that lowers entry speeds the previous block cannot reach
  at its acceleration.
- ``grbl/stepper.c`` ``st_prep_buffer``: each block runs a trapezoid: accelerate
  toward its nominal speed, cruise, decelerate to the next block's entry speed (to
  rest after the last). ``st_update_plan_block_parameters``: a new block re-plans the
  executing one from its present speed. A feed hold decelerates along the path at
  each block's acceleration, across block ends, to rest (``Hold:0``); a resume
  (``plan_cycle_reinitialize``) re-plans from rest.

Simplifications: the whole buffer is re-planned for every new block (GRBL stops at
its "planned" pointer: the same plan); the executing block is planned over its
remaining distance from its present speed; the stepper's segment buffer (about
40-50 ms of steps prepared ahead at 100 Hz acceleration ticks) is not modelled, so
a new plan acts at once. Units: mm (deg on A), s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

REVERSAL_COS = 0.999999
MINIMUM_JUNCTION_SPEED = 0.0      # mm/s (config.h: 0.0 mm/min)
MINIMUM_FEED_RATE = 1.0 / 60.0    # mm/s (config.h: 1.0 mm/min)


def _limit_by_axes(limits: list[float], unit: list[float]) -> float:
    """The largest path value no axis exceeds along ``unit`` (limit_value_by_axis_maximum)."""
    return min((lim / abs(u) for lim, u in zip(limits, unit, strict=True) if u), default=0.0)


@dataclass
class Block:
    """One planned line: from ``start`` along ``unit`` for ``length`` mm."""

    start: list[float]
    unit: list[float]
    length: float
    accel: float                 # mm/s^2 along the path
    nominal: float               # mm/s
    max_entry_sqr: float         # (mm/s)^2
    entry_sqr: float = 0.0
    done: float = 0.0            # mm run so far
    jog: bool = False

    def point(self, s: float) -> list[float]:
        return [p + u * s for p, u in zip(self.start, self.unit, strict=True)]


class Planner:
    """The planner ring (``capacity`` usable blocks) and the running block.

    ``add`` is ``plan_buffer_line`` (returns False for a zero-length line);
    ``advance(dt)`` runs the blocks for ``dt`` s; ``hold()`` / ``resume()`` the feed
    hold; ``clear(position)`` a reset (``plan_reset``, ``plan_sync_position``)."""

    def __init__(self, n_axes: int, capacity: int) -> None:
        self.capacity = capacity
        self.blocks: list[Block] = []
        self.position = [0.0] * n_axes          # planner position: the last target (mm)
        self.here = [0.0] * n_axes              # where the machine is on the path
        self.speed = 0.0                        # mm/s along the path
        self.holding = False
        self._prev_unit = [0.0] * n_axes
        self._prev_nominal = 0.0
        self.junctions: list[float] = []
        """The path speed (mm/s) at every block end passed (0 after the last block)."""

    # -- queries -------------------------------------------------------------------------
    @property
    def full(self) -> bool:
        return len(self.blocks) >= self.capacity

    @property
    def busy(self) -> bool:
        """Blocks to run and not standing in a finished hold."""
        return bool(self.blocks) and not (self.holding and self.speed == 0.0)

    @property
    def held(self) -> bool:
        return self.holding and self.speed == 0.0

    def velocity(self) -> list[float]:
        """Per-axis velocity now (mm/s, deg/s)."""
        if not self.blocks or self.speed == 0.0:
            return [0.0] * len(self.here)
        return [u * self.speed for u in self.blocks[0].unit]

    # -- planning --------------------------------------------------------------------------
    def clear(self, position: list[float]) -> None:
        self.blocks = []
        self.position, self.here = list(position), list(position)
        self.speed, self.holding = 0.0, False
        self._prev_unit = [0.0] * len(position)
        self._prev_nominal = 0.0

    def add(self, target: list[float], feed: float, rapid: bool, jog: bool,
            rates: list[float], accels: list[float], deviation: float) -> bool:
        """Queue a line to ``target`` (mm) at ``feed`` mm/min (``rapid``: at the rapid
        rate); ``rates`` mm/s and ``accels`` mm/s^2 per axis; ``deviation`` = $11 mm."""
        delta = [t - p for t, p in zip(target, self.position, strict=True)]
        length = math.sqrt(sum(d * d for d in delta))
        if length < 1e-9:
            return False                            # PLAN_EMPTY_BLOCK: still ok
        unit = [d / length for d in delta]
        accel = _limit_by_axes(accels, unit)
        rapid_rate = _limit_by_axes(rates, unit)
        nominal = rapid_rate if rapid else min(feed / 60.0, rapid_rate)
        nominal = max(nominal, MINIMUM_FEED_RATE)
        if not self.blocks:
            junction_sqr = 0.0                      # starting from rest
        else:
            cos = -sum(p * u for p, u in zip(self._prev_unit, unit, strict=True))
            if cos > REVERSAL_COS:
                junction_sqr = MINIMUM_JUNCTION_SPEED ** 2
            elif cos < -REVERSAL_COS:
                junction_sqr = math.inf
            else:
                ju = [u - p for u, p in zip(unit, self._prev_unit, strict=True)]
                n = math.sqrt(sum(v * v for v in ju))
                ja = _limit_by_axes(accels, [v / n for v in ju])
                s = math.sqrt(0.5 * (1.0 - cos))
                junction_sqr = max(MINIMUM_JUNCTION_SPEED ** 2,
                                   ja * deviation * s / (1.0 - s))
        max_entry = min(junction_sqr, nominal * nominal, self._prev_nominal ** 2)
        self.blocks.append(Block(list(self.position), unit, length, accel, nominal,
                                 max_entry, jog=jog))
        self._prev_unit, self._prev_nominal = unit, nominal
        self.position = list(target)
        self._recalculate()
        return True

    def _recalculate(self) -> None:
        """Reverse pass to rest at the newest block, then forward pass; block 0 runs
        from the present speed over what it has left."""
        b = self.blocks
        if self.holding:
            return                                  # re-planned on resume
        nxt = 0.0                                   # the last block ends at rest
        for k in range(len(b) - 1, 0, -1):
            b[k].entry_sqr = min(b[k].max_entry_sqr, nxt + 2.0 * b[k].accel * b[k].length)
            nxt = b[k].entry_sqr
        if not b:
            return
        b[0].entry_sqr = self.speed * self.speed
        reach = b[0].entry_sqr + 2.0 * b[0].accel * (b[0].length - b[0].done)
        for k in range(1, len(b)):
            b[k].entry_sqr = min(b[k].entry_sqr, reach)
            reach = b[k].entry_sqr + 2.0 * b[k].accel * b[k].length

    def hold(self) -> None:
        self.holding = True

    def resume(self) -> None:
        """plan_cycle_reinitialize: from rest, re-planned."""
        self.holding = False
        self.speed = 0.0
        self._recalculate()

    # -- execution -------------------------------------------------------------------------
    def _exit_sqr(self) -> float:
        if self.holding or len(self.blocks) < 2:
            return 0.0
        return self.blocks[1].entry_sqr

    def advance(self, dt: float) -> None:
        """Run for ``dt`` s (constant-acceleration pieces, exact at phase changes)."""
        for _ in range(1000):
            if dt <= 0.0 or not self.blocks or self.held:
                break
            b = self.blocks[0]
            left = b.length - b.done
            v, a = self.speed, b.accel
            ve2 = self._exit_sqr()
            if left <= 1e-9:
                self._next_block(math.sqrt(ve2))
                continue
            if self.holding:
                acc = -a
                stop_at = v * v / (2.0 * a)
                if stop_at <= left:
                    tau = v / a if v > 0 else 0.0
                    if dt >= tau:
                        b.done += stop_at
                        self.speed = 0.0
                        self.here = b.point(b.done)
                        break
                else:
                    tau = (v - math.sqrt(max(0.0, v * v - 2.0 * a * left))) / a
                    if dt >= tau:
                        self.speed = math.sqrt(max(0.0, v * v - 2.0 * a * left))
                        dt -= tau
                        self._next_block(self.speed)
                        continue
            elif (v * v - ve2) / (2.0 * a) >= left - 1e-9:   # decelerate to the exit
                acc = -(v * v - ve2) / (2.0 * left) if v * v > ve2 else 0.0
                if acc < 0.0:
                    tau = (v - math.sqrt(max(0.0, v * v + 2.0 * acc * left))) / -acc
                else:
                    tau = left / v if v > 0 else math.inf
                if dt >= tau:
                    dt -= tau
                    self._next_block(math.sqrt(ve2))
                    continue
            elif v < b.nominal - 1e-9:                         # accelerate
                acc = a
                peak = min(b.nominal, math.sqrt(0.5 * (v * v + ve2) + a * left))
                tau = (peak - v) / a
                if dt >= tau:
                    b.done += (peak * peak - v * v) / (2.0 * a)
                    self.speed = peak
                    dt -= tau
                    continue
            else:                                               # cruise
                acc = 0.0
                v = self.speed = min(v, b.nominal)
                tau = (left - (v * v - ve2) / (2.0 * a)) / v
                if dt >= tau:
                    b.done += v * tau
                    dt -= tau
                    continue
            b.done += v * dt + 0.5 * acc * dt * dt
            self.speed = max(0.0, v + acc * dt)
            dt = 0.0
        if self.blocks:
            b = self.blocks[0]
            self.here = b.point(min(b.done, b.length))

    def _next_block(self, speed: float) -> None:
        b = self.blocks.pop(0)
        self.junctions.append(speed if self.blocks else 0.0)
        self.here = b.point(b.length)
        self.speed = speed
        if not self.blocks:
            self.here = list(self.position)
            self.speed = 0.0
