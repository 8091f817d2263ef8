"""Queued paths on CiA 402 drives: buffered set-points in profile position mode.

``run_path(gantry, waypoints, speed, timeout, motion, stops)`` streams the path to
the drives of a ``Canopen402Gantry`` (docs/protocols/canopen-gantry.md,
"Queued paths"). Per segment (waypoint k-1 -> k) every axis that moves
gets a set-point whose profile velocity, acceleration, deceleration
(0x6081/0x6083/0x6084) are its distance times the segment's common factor
(``Canopen402Gantry._line``: the axes of a segment arrive together) and
end velocity 0x6082 = its profile velocity. The set-point goes out with
controlword bit 5 = 0 (buffered; the path's first set-point of an axis
has bit 5 = 1 so that nothing left in a drive's buffer runs) as soon as
the drive's buffer is free (set-point acknowledge, bit 12, back to 0),
so the next one waits in the drive while the current one runs. Bit 9
(change on set-point) = 1 when the axis goes on in the same direction
through a waypoint with a blend zone: the drive passes that target at
speed, and the next segment can stop it from that speed within its
distance; a waypoint is passed by every axis of its segment or by none
(one that stopped while the others passed would arrive half a ramp
later and start the next segment out of step). Otherwise 0: the axes stop
there together (a corner where one turns back, or stops).

An axis that stands still in segment k-1 and moves in k would start at
once from a buffered set-point (its drive has nothing in progress), so
its set-point is held on the host until the axes of segment k-1 are
within the blend zone of waypoint k-1 (their position from the TPDOs),
or there (zone 0): the corner is cut as the host planner cuts it.

A waypoint is passed when every axis that moves in its segment is done
with its set-point: the drive took the next set-point (bit 12 fell after
the next one's handshake) or, for the last one, target reached (bit 10)
with nothing buffered. ``motion.arrived`` gets the waypoint as the drives
count it (the set-point targets in increments times the scale).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.canopen import cia402
from drivers.errors import DeviceFault, DeviceTimeout
from drivers.gantry.base import AXES, Motion, Pose

_XYZ = ("x", "y", "z")


@dataclass
class _AxisPath:
    """One axis's set-points of the path: ``sent`` segment indices in order,
    ``done`` how many of them the drive has finished (passed or reached)."""

    sent: list[int] = field(default_factory=list)
    done: int = 0
    handshake: int | None = None     # status sequence number after the last bit-4 clear


def _segments(start: Pose, poses: list[Pose], scale: dict[str, float]
              ) -> list[dict[str, int]]:
    """Per segment, the signed distance of each axis in increments."""
    out, here = [], {ax: round(getattr(start, ax) / scale[ax]) for ax in AXES}
    for p in poses:
        tgt = {ax: round(getattr(p, ax) / scale[ax]) for ax in AXES}
        out.append({ax: tgt[ax] - here[ax] for ax in AXES})
        here = tgt
    return out


async def run_path(g, waypoints, speed: float, timeout: float, motion: Motion,
                   stops: int) -> None:
    """Run ``waypoints`` (``Waypoint``) on gantry ``g`` (see the module docstring);
    ``stops``: the gantry's ``stop_count`` when the path was queued."""
    assert g._loop is not None
    loop = g._loop
    g._guard(stops, "path")
    scale = {ax: a.cfg.scale for ax, a in g.axes.items()}
    start = g._pose()
    poses = [w.pose for w in waypoints]
    n = len(poses)
    dist = _segments(start, poses, scale)
    targets = [{ax: round(getattr(p, ax) / scale[ax]) for ax in AXES} for p in poses]
    moving = [[ax for ax in AXES if abs(d[ax]) > 1] for d in dist]
    state = {ax: _AxisPath() for ax in AXES}
    t0 = loop.time()
    ack, reached = cia402.SW_SET_POINT_ACK, cia402.SW_TARGET_REACHED

    # per segment: the straight line's profiles, the velocity capped at the peak
    # the trapezoid reaches (the same motion; a target passed at it is passed at
    # the speed the segment had there)
    prof: list[dict[str, tuple[int, int, int]]] = []
    for k in range(n):
        line = g._line(dict(zip(AXES, poses[k].as_tuple(), strict=True)), speed,
                       start=(start if k == 0 else poses[k - 1]))
        prof.append({ax: (min(v, max(1, math.isqrt(acc * abs(dist[k][ax])))), acc, dec)
                     for ax, (v, acc, dec) in line.items()})

    def passes(ax: str, k: int) -> bool:
        """Could axis ``ax`` pass waypoint k-1 at speed into segment k? On in the
        same direction, and segment k stops it from that speed within its
        distance (no overshoot)."""
        if ax not in moving[k] or dist[k - 1][ax] * dist[k][ax] <= 0:
            return False
        v = prof[k - 1][ax][0]
        return v * v / (2.0 * prof[k][ax][2]) <= abs(dist[k][ax])

    # a waypoint is passed by all the axes of its segment or by none: one that
    # stopped while the others passed would arrive half a ramp later, and the
    # next segment would start out of step
    blended = [k > 0 and waypoints[k - 1].blend > 0.0 and bool(moving[k - 1])
               and all(passes(ax, k) for ax in moving[k - 1]) for k in range(n)]

    def through(ax: str, k: int) -> bool:
        """Bit 9 with segment k's set-point: pass waypoint k-1 at speed."""
        return blended[k] and ax in moving[k - 1]

    def end_velocity(ax: str, k: int) -> int:
        """0x6082 of segment k's set-point: the speed to pass its target at."""
        if k + 1 < n and through(ax, k + 1):
            return min(prof[k][ax][0], prof[k + 1][ax][0])
        return prof[k][ax][0]

    def done_count(ax: str) -> int:
        """How many of the axis's set-points the drive has finished."""
        s, a = state[ax], g.axes[ax]
        if not s.sent:
            return 0
        fresh = s.handshake is not None and a.status_seq >= s.handshake and a.fresh
        if not fresh:
            return s.done
        if a.sw & cia402.SW_FOLLOWING_ERROR:
            raise DeviceFault(a.device, "following error")
        if not a.sw & ack:
            if a.sw & reached:
                return len(s.sent)
            return max(s.done, len(s.sent) - 1)
        return s.done

    def done_with(ax: str, k: int) -> bool:
        s = state[ax]
        return k in s.sent and s.sent.index(k) < done_count(ax)

    def waypoint_done(k: int) -> bool:
        return all(done_with(ax, k) for ax in moving[k])

    def gate(k: int) -> bool:
        """May segment k's set-points go out now?"""
        for ax in moving[k]:
            s = state[ax]
            if len(s.sent) - done_count(ax) > 1:
                return False                    # the drive's buffer is full
            if s.handshake is None and s.sent:
                return False
        if k == 0:
            return True
        idle = [ax for ax in moving[k] if ax not in moving[k - 1]]
        if not idle or waypoint_done(k - 1):
            return True
        r = waypoints[k - 1].blend
        if r <= 0.0:
            return False
        left = math.sqrt(sum(((targets[k - 1][ax] - g.axes[ax].pos) * scale[ax]) ** 2
                             for ax in _XYZ if ax in moving[k - 1]))
        return left <= r

    async def send(k: int) -> None:
        axes = [g.axes[ax] for ax in moving[k]]
        if not axes:
            return
        g._guard(stops, f"path set-point {k}")
        await g._set_profiles(prof[k], stops, axes=moving[k],
                              end_velocity={ax: end_velocity(ax, k) for ax in moving[k]})
        g._guard(stops, f"path set-point {k}")
        words = {}
        for a in axes:
            first = not state[a.name].sent
            cw = cia402.ENABLE_OPERATION
            if first:
                cw |= cia402.CW_CHANGE_IMMEDIATELY
            elif through(a.name, k):
                cw |= cia402.CW_CHANGE_ON_SET_POINT
            words[a.name] = cw
            state[a.name].handshake = None
            g._send(a, cw | cia402.CW_NEW_SET_POINT, targets[k][a.name])
            state[a.name].sent.append(k)
        for a in axes:
            await g._confirm(a)
        await g._wait(lambda: all(a.fresh and a.sw & ack for a in axes), min(timeout, 1.0),
                      f"set-point {k} acknowledge", stops=stops, poll=axes)
        g._guard(stops, f"path set-point {k}")
        for a in axes:
            g._send(a, words[a.name])
        for a in axes:
            await g._confirm(a)
            state[a.name].handshake = a.confirm_seq

    sent_k, reported = 0, 0
    try:
        while reported < n:
            for ax in AXES:
                state[ax].done = done_count(ax)
            while reported < n and waypoint_done(reported):
                motion.arrived(Pose(*(targets[reported][ax] * scale[ax] for ax in AXES)))
                reported += 1
            if reported == n:
                break
            if sent_k < n and gate(sent_k):
                await send(sent_k)
                sent_k += 1
                continue
            left = t0 + motion.arrivals[reported] + timeout - loop.time()
            if left <= 0:
                raise DeviceTimeout(g.name, f"path waypoint {reported} {poses[reported]}: "
                                            f"not passed within {timeout} s of its predicted "
                                            f"arrival ({motion.arrivals[reported]:.2f} s)")
            was = (reported, sent_k)

            def changed(was=was) -> bool:
                for ax in AXES:
                    state[ax].done = done_count(ax)
                r = was[0]
                return waypoint_done(r) or (was[1] < n and gate(was[1]))
            busy = [g.axes[ax] for ax in AXES if state[ax].sent]
            try:
                await g._wait(changed, left, f"path waypoint {reported}", stops=stops,
                              poll=busy)
            except DeviceTimeout:
                late = [ax for ax in moving[reported] if not done_with(ax, reported)]
                raise DeviceTimeout(
                    g.axes[late[0]].device if late else g.name,
                    f"path waypoint {reported} {poses[reported]}: not passed within "
                    f"{timeout} s of its predicted arrival "
                    f"({motion.arrivals[reported]:.2f} s)") from None
    except DeviceTimeout:
        await g._halt()
        raise
