"""Kinematic gantry model: per-axis trapezoidal profiles, time-synchronised.

Used by the simulated world to move the gripper and by the wire-level
emulators (CANopen drives, GRBL controller) that sit in front of it.
``GantryModel.command`` moves axes together on one time base; the
per-axis methods (``command_axis``, ``stop_axis``) move one axis on its own
trapezoid with its own speed, acceleration and deceleration, starting from
its current velocity, as an independent servo drive does; ``follow`` takes
axes from an outside source (drives in other processes).
Units: metres, radians, seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

AXES = ("x", "y", "z", "yaw")


@dataclass
class AxisProfile:
    """A rest-to-rest move from ``start`` to ``end`` with limits ``v``, ``a``.

    ``duration`` is the minimal time; ``stretch`` (>= duration) slows the
    move so several axes finish together.
    """

    start: float
    end: float
    v: float
    a: float
    duration: float = 0.0
    t_acc: float = 0.0
    v_peak: float = 0.0

    def __post_init__(self) -> None:
        self.plan(None)

    def plan(self, total: float | None) -> None:
        d = abs(self.end - self.start)
        if d == 0.0:
            self.duration, self.t_acc, self.v_peak = 0.0, 0.0, 0.0
            return
        t_min = _min_time(d, self.v, self.a)
        T = t_min if total is None or total < t_min else total
        # Solve for the peak speed that covers d in T with acceleration a:
        # d = vp * (T - vp / a)  ->  vp = (a T - sqrt(a^2 T^2 - 4 a d)) / 2
        disc = max(0.0, self.a * self.a * T * T - 4.0 * self.a * d)
        vp = 0.5 * (self.a * T - math.sqrt(disc))
        self.duration, self.t_acc, self.v_peak = T, vp / self.a, vp

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time ``t`` after the start."""
        if self.duration == 0.0 or t >= self.duration:
            return self.end, 0.0
        t = max(0.0, t)
        sgn = 1.0 if self.end >= self.start else -1.0
        a, vp, ta, T = self.a, self.v_peak, self.t_acc, self.duration
        if t < ta:
            s, v = 0.5 * a * t * t, a * t
        elif t < T - ta:
            s, v = 0.5 * a * ta * ta + vp * (t - ta), vp
        else:
            r = T - t
            s, v = abs(self.end - self.start) - 0.5 * a * r * r, a * r
        return self.start + sgn * s, sgn * v


@dataclass
class DecelProfile:
    """Slowing from speed ``v0`` (signed) at ``start`` to rest at deceleration ``a`` > 0."""

    start: float
    v0: float
    a: float
    duration: float = 0.0
    end: float = 0.0

    def __post_init__(self) -> None:
        self.duration = abs(self.v0) / self.a if self.a > 0 else 0.0
        self.end = self.start + 0.5 * self.v0 * self.duration

    def at(self, t: float) -> tuple[float, float]:
        """(position, velocity) at time ``t`` after the start."""
        if t >= self.duration:
            return self.end, 0.0
        t = max(0.0, t)
        sgn = 1.0 if self.v0 >= 0 else -1.0
        return self.start + self.v0 * t - 0.5 * sgn * self.a * t * t, self.v0 - sgn * self.a * t


def _min_time(d: float, v: float, a: float) -> float:
    if d <= v * v / a:  # triangular profile
        return 2.0 * math.sqrt(d / a)
    return d / v + v / a


@dataclass(frozen=True)
class Segment:
    """Constant acceleration ``a`` for ``dur`` s from position ``p``, velocity ``v``."""

    dur: float
    p: float
    v: float
    a: float

    def at(self, t: float) -> tuple[float, float]:
        return self.p + self.v * t + 0.5 * self.a * t * t, self.v + self.a * t


def plan_axis(p0: float, v0: float, end: float, v: float, a: float, d: float,
              v_end: float = 0.0) -> list[Segment]:
    """Segments from (``p0``, ``v0``) to rest at ``end`` with speed limit ``v``,
    acceleration ``a`` and deceleration ``d`` (all > 0): decelerate first if
    moving away, too fast, or unable to stop in time (then come back).
    ``v_end`` > 0: pass ``end`` at that speed (toward it, at most ``v``; less
    if it cannot be reached over the distance, more if the axis cannot slow
    down to it in time) instead of stopping there; the last segment is then
    a zero-length one at ``end`` with the passing velocity."""
    if not (v > 0 and a > 0 and d > 0):
        raise ValueError(f"axis limits must be > 0, got v={v}, a={a}, d={d}")
    if v_end > 0.0 and end != p0:
        through = _plan_through(p0, v0, end, v, a, d, min(v_end, v))
        if through is not None:
            return through
    segs: list[Segment] = []
    p, u = p0, v0
    for _ in range(4):
        dist = end - p
        s = 1.0 if dist > 0 else -1.0 if dist < 0 else (1.0 if u < 0 else -1.0)
        toward = u * s          # speed toward the target (negative: away)
        if dist == 0.0 and u == 0.0:
            return segs or [Segment(0.0, end, 0.0, 0.0)]
        if toward < 0 or toward * toward / (2 * d) > abs(dist) + 1e-12:
            seg = Segment(abs(u) / d, p, u, -math.copysign(d, u))
        elif toward > v * (1 + 1e-9):
            seg = Segment((toward - v) / d, p, u, -s * d)
        else:
            D = abs(dist)
            vp = min(v, math.sqrt((D + toward * toward / (2 * a)) / (0.5 / a + 0.5 / d)))
            vp = max(vp, toward)
            t1 = (vp - toward) / a
            d1 = (vp * vp - toward * toward) / (2 * a)
            d3 = vp * vp / (2 * d)
            t2 = max(0.0, D - d1 - d3) / vp if vp > 0 else 0.0
            for dur, acc in ((t1, s * a), (t2, 0.0), (vp / d, -s * d)):
                if dur > 0:
                    segs.append(Segment(dur, p, u, acc))
                    p, u = segs[-1].at(dur)
            segs.append(Segment(0.0, end, 0.0, 0.0))   # exact end point
            return segs
        segs.append(seg)
        p, u = seg.at(seg.dur)
    raise RuntimeError(f"plan_axis did not converge from {p0}, {v0} to {end}")


def _plan_through(p0: float, v0: float, end: float, v: float, a: float, d: float,
                  ve: float) -> list[Segment] | None:
    """``plan_axis`` with a passing speed ``ve`` > 0 at ``end``; None when the axis
    moves away from ``end`` (then it must turn first: a rest-to-rest plan)."""
    D = abs(end - p0)
    s = 1.0 if end > p0 else -1.0
    u = v0 * s                                   # speed toward the target
    if u < 0.0:
        return None
    segs: list[Segment] = []
    p = p0
    if u > v * (1 + 1e-9):                       # slower profile: slow down first
        t = (u - v) / d
        if u * t - 0.5 * d * t * t >= D:
            t = (u - math.sqrt(max(0.0, u * u - 2 * d * D))) / d
            segs.append(Segment(t, p, s * u, -s * d))
            return [*segs, Segment(0.0, end, s * (u - d * t), 0.0)]
        segs.append(Segment(t, p, s * u, -s * d))
        p, u = p + s * (u * t - 0.5 * d * t * t), v
        D = abs(end - p)
    if (u * u - ve * ve) / (2 * d) >= D:         # cannot slow to ve: pass faster
        t = (u - math.sqrt(max(0.0, u * u - 2 * d * D))) / d
        segs.append(Segment(t, p, s * u, -s * d))
        return [*segs, Segment(0.0, end, s * (u - d * t), 0.0)]
    ve = min(ve, math.sqrt(u * u + 2 * a * D))   # as fast as the distance allows
    vp = math.sqrt((D + u * u / (2 * a) + ve * ve / (2 * d)) / (0.5 / a + 0.5 / d))
    vp = max(min(v, vp), u, ve)
    t1, d1 = (vp - u) / a, (vp * vp - u * u) / (2 * a)
    t3, d3 = (vp - ve) / d, (vp * vp - ve * ve) / (2 * d)
    t2 = max(0.0, D - d1 - d3) / vp
    for dur, acc in ((t1, s * a), (t2, 0.0), (t3, -s * d)):
        if dur > 0:
            segs.append(Segment(dur, p, s * u, acc))
            p, w = segs[-1].at(dur)
            u = w * s
    return [*segs, Segment(0.0, end, s * ve, 0.0)]


@dataclass
class AxisMove:
    """One axis on its own segments; ``t`` s since the start."""

    segments: list[Segment]
    t: float = 0.0

    @property
    def duration(self) -> float:
        return sum(s.dur for s in self.segments)

    def at(self, t: float) -> tuple[float, float]:
        for s in self.segments:
            if t < s.dur:
                return s.at(max(0.0, t))
            t -= s.dur
        last = self.segments[-1]
        return last.at(last.dur)[0], 0.0

    @classmethod
    def legs(cls, p0: float, v0: float, legs) -> tuple[AxisMove, list[float]]:
        """One move through several legs ``(end, v, a, d, v_end)``, each planned
        from where and how fast the one before ends (``plan_axis``); returns the
        move and the time (s from its start) each leg ends."""
        segs: list[Segment] = []
        ends: list[float] = []
        p, u, t = p0, v0, 0.0
        for end, v, a, d, v_end in legs:
            leg = plan_axis(p, u, float(end), v, a, d, v_end)
            segs.extend(leg)
            t += sum(sg.dur for sg in leg)
            ends.append(t)
            p, u = leg[-1].at(leg[-1].dur)
        return cls(segs), ends


@dataclass
class GantryModel:
    """Four axes moving on synchronised trapezoids; time advances by ``step``.

    limits: axis -> (v_max, a_max). ``command`` starts a move from the
    current position (a move in progress is replaced, starting from rest at
    the current point: a simplification that real drives blend smoothly).
    """

    limits: dict[str, tuple[float, float]] = field(
        default_factory=lambda: {
            "x": (2.0, 10.0), "y": (2.0, 10.0), "z": (1.5, 10.0), "yaw": (6.0, 30.0),
        }
    )
    position: dict[str, float] = field(default_factory=lambda: dict.fromkeys(AXES, 0.0))
    _profiles: dict[str, AxisProfile | DecelProfile] = field(default_factory=dict)
    _t: float = 0.0
    _axis_moves: dict[str, AxisMove] = field(default_factory=dict)
    _follow: object = None
    _followed: dict[str, float] = field(default_factory=dict)
    _plan: object = None            # a drivers.gantry.path.PathPlan in progress
    _plan_t: float = 0.0

    def command(self, target: dict[str, float], speed: float = 1.0) -> float:
        """Start a move to ``target`` (a subset of axes); returns its duration (s)."""
        if not 0.0 < speed <= 1.0:
            raise ValueError(f"speed scale {speed} not in (0, 1]")
        profiles = {}
        for ax, end in target.items():
            v, a = self.limits[ax]
            profiles[ax] = AxisProfile(self.position[ax], float(end), v * speed, a * speed * speed)
        total = max((p.duration for p in profiles.values()), default=0.0)
        for p in profiles.values():
            p.plan(total)
        self._profiles, self._t = profiles, 0.0
        self._axis_moves = {}
        self._plan = None               # a new move replaces a path in progress
        return total

    def command_plan(self, plan) -> float:
        """Run a planned path (``drivers.gantry.path.PathPlan``) from now; it must
        start where the axes stand. Returns its duration (s)."""
        self._profiles, self._axis_moves = {}, {}
        self._plan, self._plan_t = plan, 0.0
        return float(plan.duration)

    def move_axes(self, target: dict[str, float], v: dict[str, float],
                  a: dict[str, float]) -> float:
        """Start rest-to-rest moves of the axes in ``target``, each at its own
        speed ``v[ax]`` and acceleration ``a[ax]`` (not synchronised: each axis
        takes its own minimal time). Axes given limits proportional to their
        distances finish together, on a straight line. Returns the longest
        duration (s). The model's own ``limits`` are not applied: the caller
        is the device that sets them."""
        profiles: dict[str, AxisProfile | DecelProfile] = {}
        for ax, end in target.items():
            if not (v[ax] > 0.0 and a[ax] > 0.0):
                raise ValueError(f"axis {ax}: speed {v[ax]} and acceleration {a[ax]} must be > 0")
            profiles[ax] = AxisProfile(self.position[ax], float(end), float(v[ax]), float(a[ax]))
        self._profiles, self._t = profiles, 0.0
        return max((p.duration for p in profiles.values()), default=0.0)

    def decelerate(self, a: dict[str, float]) -> float:
        """Slow every moving axis to rest from its present speed at ``a[ax]``
        (axes not in ``a``: at their own limit). Decelerations proportional to
        the axes' speeds keep a straight line straight. Returns the time to
        rest (s)."""
        vel = self.velocity()
        profiles: dict[str, AxisProfile | DecelProfile] = {}
        for ax, v in vel.items():
            if v != 0.0:
                acc = a.get(ax, self.limits[ax][1])
                profiles[ax] = DecelProfile(self.position[ax], v, acc if acc > 0 else 1e-9)
        self._profiles, self._t = profiles, 0.0
        return max((p.duration for p in profiles.values()), default=0.0)

    def halt(self) -> None:
        """Stop where the axes are now (an ideal quick stop)."""
        self._profiles = {}
        self._axis_moves = {}
        self._plan = None

    # -- one axis on its own (an independent drive) ------------------------------
    def axis_velocity(self, ax: str) -> float:
        """Velocity of one axis now (m/s, rad/s)."""
        if ax in self._followed:
            return self._followed[ax]
        if self._plan is not None:
            return self._plan.at(self._plan_t)[1][ax]
        if ax in self._axis_moves:
            m = self._axis_moves[ax]
            return m.at(m.t)[1]
        if ax in self._profiles:
            return self._profiles[ax].at(self._t)[1]
        return 0.0

    def command_axis(self, ax: str, end: float, v: float, a: float, d: float | None = None
                     ) -> float:
        """Move axis ``ax`` alone to ``end`` at up to ``v`` with acceleration ``a``
        and deceleration ``d`` (default ``a``), from where it is and how fast it
        moves now; other axes go on. Returns the move's duration (s)."""
        m = AxisMove(plan_axis(self.position[ax], self.axis_velocity(ax), float(end),
                               v, a, a if d is None else d))
        self._profiles.pop(ax, None)
        self._axis_moves[ax] = m
        return m.duration

    def command_axis_legs(self, ax: str, legs) -> list[float]:
        """Move axis ``ax`` alone through ``legs`` = [(end, v, a, d, v_end), ...]
        (``AxisMove.legs``) from where and how fast it moves now; returns the time
        from now (s) at which each leg ends."""
        m, ends = AxisMove.legs(self.position[ax], self.axis_velocity(ax), legs)
        self._profiles.pop(ax, None)
        self._axis_moves[ax] = m
        return ends

    def axis_elapsed(self, ax: str) -> float | None:
        """Seconds since the axis's own move (``command_axis*``) began; None if none."""
        m = self._axis_moves.get(ax)
        return None if m is None else m.t

    def stop_axis(self, ax: str, d: float) -> float:
        """Decelerate axis ``ax`` at ``d`` to rest; returns the time to stand still."""
        u = self.axis_velocity(ax)
        self._profiles.pop(ax, None)
        if u == 0.0:
            self._axis_moves.pop(ax, None)
            return 0.0
        m = AxisMove([Segment(abs(u) / d, self.position[ax], u, -math.copysign(d, u))])
        self._axis_moves[ax] = m
        return m.duration

    def axis_moving(self, ax: str) -> bool:
        if ax in self._followed:
            return self._followed[ax] != 0.0
        if ax in self._axis_moves:
            m = self._axis_moves[ax]
            return m.t < m.duration
        return ax in self._profiles and self._t < self._profiles[ax].duration

    def follow(self, source) -> None:
        """Take axes from ``source()`` -> {axis: (position, velocity)} on every
        step (axes driven elsewhere, e.g. drives in other processes); None ends it."""
        self._follow = source
        self._followed = {}

    @property
    def moving(self) -> bool:
        return ((self._plan is not None and self._plan_t < self._plan.duration)
                or any(self._t < p.duration for p in self._profiles.values())
                or any(m.t < m.duration for m in self._axis_moves.values())
                or any(v != 0.0 for v in self._followed.values()))

    def remaining(self) -> float:
        """Seconds until the current move completes (0 when idle)."""
        plan = [self._plan.duration - self._plan_t] if self._plan is not None else []
        return max([p.duration - self._t for p in self._profiles.values()]
                   + [m.duration - m.t for m in self._axis_moves.values()] + plan, default=0.0)

    def step(self, dt: float) -> None:
        if self._plan is not None:
            self._plan_t += dt
            self.position.update(self._plan.at(self._plan_t)[0])
            if self._plan_t >= self._plan.duration:
                self._plan = None
        self._t += dt
        for ax, p in self._profiles.items():
            self.position[ax] = p.at(self._t)[0]
        if self._profiles and not any(self._t < p.duration for p in self._profiles.values()):
            self._profiles = {}
        for ax, m in list(self._axis_moves.items()):
            m.t += dt
            self.position[ax] = m.at(m.t)[0]
            if m.t >= m.duration:
                del self._axis_moves[ax]
        if self._follow is not None:
            got = self._follow()
            self._followed = {ax: float(v) for ax, (_, v) in got.items()}
            for ax, (p, _) in got.items():
                self.position[ax] = float(p)

    def velocity(self) -> dict[str, float]:
        return {ax: self.axis_velocity(ax) for ax in AXES}
