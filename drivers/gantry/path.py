"""Blended paths: waypoints the gantry runs through without stopping at each.

Pure planning (no I/O): ``plan_path(start, waypoints, limits, speed)`` gives a
``PathPlan`` — where the gantry is at any time of the path and when it
reaches each waypoint — for the sim gantry to run and for every backend to
predict arrival times with (conveyor tracking shifts its targets by the belt
travel until then).

The blend is a zone, as robot controllers' "zone data" are: a waypoint with
``blend`` = r m is not stopped at; the next segment starts when the current
one has r m left (or, if sooner, when the current one begins to decelerate
and the next one can accelerate over the same time). Each segment is a
rest-to-rest move between the ideal waypoints, synchronised over its axes
(trapezoids per axis, stretched so all end together: a straight line); the
path is the sum of the segments' displacements, overlapped in time at the
zones. Over an overlap one segment decelerates while the next accelerates,
so an axis the two share never goes faster than either segment's peak, and
its acceleration stays within the limit (a corner where an axis turns back
is not blended: there the two decelerations would add up); the overlap is
then at most the shorter ramp. Two segments that share no axis (a travel in
x-y and a drop in z) overlap for as long as the zone lasts: each axis still
follows one segment at a time. A segment never begins before the one two
back has ended (at most two overlap). The path passes within r of the waypoint.
``blend`` = 0 stops exactly at the waypoint (a rest-to-rest move, as
``move_to``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

from drivers.gantry.base import AXES, MotionLimits, Pose

__all__ = ["PathPlan", "Waypoint", "plan_path", "rest_to_rest"]


@dataclass(frozen=True)
class Waypoint:
    """A pose to pass through; ``blend`` (m) its zone radius (0: stop there)."""

    pose: Pose
    blend: float = 0.0

    def __post_init__(self) -> None:
        if not (math.isfinite(self.blend) and self.blend >= 0.0):
            raise ValueError(f"blend must be a finite zone radius >= 0 m, got {self.blend}")


def _trap_time(d: float, v: float, a: float) -> float:
    d = abs(d)
    if d == 0.0:
        return 0.0
    return 2.0 * math.sqrt(d / a) if d <= v * v / a else d / v + v / a


@dataclass(frozen=True)
class _Axis:
    """One axis of a segment: from p0 by d (signed) in T s with acceleration a."""

    p0: float
    d: float
    a: float
    T: float
    ta: float          # ramp time (accelerating = decelerating)
    vp: float          # peak speed

    @classmethod
    def plan(cls, p0: float, d: float, a: float, T: float) -> _Axis:
        D = abs(d)
        if D == 0.0 or T <= 0.0:
            return cls(p0, 0.0, a, T, 0.0, 0.0)
        # the peak speed that covers D in T at acceleration a: D = vp (T - vp / a)
        disc = max(0.0, a * a * T * T - 4.0 * a * D)
        vp = 0.5 * (a * T - math.sqrt(disc))
        return cls(p0, d, a, T, vp / a, vp)

    def at(self, t: float) -> tuple[float, float]:
        """(displacement from p0, velocity) at ``t`` s into the segment."""
        if self.d == 0.0 or t <= 0.0:
            return 0.0, 0.0
        if t >= self.T:
            return self.d, 0.0
        sgn = 1.0 if self.d > 0 else -1.0
        a, vp, ta, T = self.a, self.vp, self.ta, self.T
        if t < ta:
            s, v = 0.5 * a * t * t, a * t
        elif t < T - ta:
            s, v = 0.5 * a * ta * ta + vp * (t - ta), vp
        else:
            r = T - t
            s, v = abs(self.d) - 0.5 * a * r * r, a * r
        return sgn * s, sgn * v


@dataclass(frozen=True)
class Segment:
    """One leg of a path: ``t0`` s after the path's start, ``duration`` s long."""

    t0: float
    start: Pose
    end: Pose
    duration: float
    axes: dict

    def displacement(self, t: float) -> tuple[dict[str, float], dict[str, float]]:
        pos, vel = {}, {}
        for ax in AXES:
            pos[ax], vel[ax] = self.axes[ax].at(t - self.t0)
        return pos, vel

    @property
    def ramp(self) -> float:
        """The shortest ramp among the moving axes (s): how long it decelerates."""
        r = [a.ta for a in self.axes.values() if a.d != 0.0]
        return min(r) if r else 0.0


def _segment(t0: float, a: Pose, b: Pose, lim: MotionLimits, speed: float) -> Segment:
    d = {ax: bv - av for ax, av, bv in zip(AXES, a.as_tuple(), b.as_tuple(), strict=True)}
    times = {}
    for ax in AXES:
        v, acc = lim.axis(ax)
        times[ax] = _trap_time(d[ax], v * speed, acc * speed * speed)
    T = max(times.values())
    axes = {ax: _Axis.plan(getattr(a, ax), d[ax], lim.axis(ax)[1] * speed * speed, T)
            for ax in AXES}
    return Segment(t0, a, b, T, axes)


def _xyz_left(seg: Segment, t: float) -> float:
    """Path distance (m, x/y/z) segment ``seg`` still has to go at ``t`` (relative)."""
    return math.sqrt(sum((seg.axes[ax].d - seg.axes[ax].at(t)[0]) ** 2 for ax in ("x", "y", "z")))


def _time_left_within(seg: Segment, r: float) -> float:
    """How long before its end segment ``seg`` is within ``r`` m of its end (s)."""
    if r <= 0.0 or seg.duration == 0.0:
        return 0.0
    if _xyz_left(seg, 0.0) <= r:
        return seg.duration
    lo, hi = 0.0, seg.duration           # find t: left(t) = r; left decreases in t
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        if _xyz_left(seg, mid) > r:
            lo = mid
        else:
            hi = mid
    return seg.duration - hi


def _reverses(a: Segment, b: Segment) -> bool:
    """An axis that moves in both and turns back: overlapping them would add two
    decelerations (twice the limit), so that corner is not blended."""
    return any(a.axes[ax].d * b.axes[ax].d < 0.0 for ax in AXES)


def _disjoint(a: Segment, b: Segment) -> bool:
    """No axis moves in both segments: overlapping them any length keeps every
    axis within its limits (each axis follows one segment at a time)."""
    return not any(a.axes[ax].d != 0.0 and b.axes[ax].d != 0.0 for ax in AXES)


@dataclass(frozen=True)
class PathPlan:
    """A planned path: its segments, the arrival times (s after the start) at
    each waypoint (when its segment's own move completes), its duration."""

    start: Pose
    segments: tuple[Segment, ...]
    arrivals: tuple[float, ...]
    duration: float

    def at(self, t: float) -> tuple[dict[str, float], dict[str, float]]:
        """({axis: position}, {axis: velocity}) at ``t`` s after the start."""
        pos = dict(zip(AXES, self.start.as_tuple(), strict=True))
        vel = dict.fromkeys(AXES, 0.0)
        for seg in self.segments:
            if t <= seg.t0:
                break
            dp, dv = seg.displacement(t)
            for ax in AXES:
                pos[ax] += dp[ax]
                vel[ax] += dv[ax]
        return pos, vel

    def pose(self, t: float) -> Pose:
        p, _ = self.at(t)
        return Pose(p["x"], p["y"], p["z"], p["yaw"])

    @property
    def end(self) -> Pose:
        return self.segments[-1].end if self.segments else self.start


def plan_path(start: Pose, waypoints: Sequence[Waypoint | Pose], limits: MotionLimits,
              speed: float = 1.0) -> PathPlan:
    """Plan ``waypoints`` from ``start`` at ``speed`` x ``limits`` (see the module
    docstring). The last waypoint is always stopped at."""
    if not 0.0 < speed <= 1.0:
        raise ValueError(f"speed scale must be in (0, 1], got {speed}")
    wps = [w if isinstance(w, Waypoint) else Waypoint(w) for w in waypoints]
    segs: list[Segment] = []
    arrivals: list[float] = []
    here, t0 = start, 0.0
    for k, wp in enumerate(wps):
        seg = _segment(t0, here, wp.pose, limits, speed)
        if segs and wps[k - 1].blend > 0.0:
            prev = segs[-1]
            within = _time_left_within(prev, wps[k - 1].blend)
            if _disjoint(prev, seg):        # no axis in both: overlap as far as the zone
                tau = min(within, prev.duration, seg.duration)
            else:
                tau = min(prev.ramp, seg.ramp, within)
            if prev.duration == 0.0 or seg.duration == 0.0 or _reverses(prev, seg):
                tau = 0.0
            # never three at once: the pairs' checks above cover two segments only
            t_free = max((q.t0 + q.duration for q in segs[:-1]), default=0.0)
            t_start = max(prev.t0 + prev.duration - tau, t_free)
            seg = _segment(t_start, here, wp.pose, limits, speed)
        segs.append(seg)
        arrivals.append(seg.t0 + seg.duration)
        here, t0 = wp.pose, seg.t0 + seg.duration
    duration = max(arrivals, default=0.0)
    return PathPlan(start, tuple(segs), tuple(arrivals), duration)


def rest_to_rest(a: Pose, b: Pose, limits: MotionLimits, speed: float = 1.0) -> float:
    """The minimal time (s) of a synchronised rest-to-rest move from a to b."""
    return plan_path(a, [b], limits, speed).duration
