"""Gantry interface: x, y, z in metres, yaw in radians, gantry frame.

Gantry frame: x along belt travel, y across the belt, z up with the belt
surface at z = 0; yaw = angle of the gripper's closing direction from +x.

The checks every backend shares live here, once (python-can's ``BusABC``
shape): ``move_to`` and ``home`` refuse while the stop is latched, check
the speed scale, the pose and the software travel limits, and that the
gantry is homed, before they call a backend's ``_move_to`` / ``_home``.
A backend writes those hooks and ``_halt``; nothing it sends can bypass
the checks.
"""

from __future__ import annotations

import abc
import math
from dataclasses import dataclass

from drivers.errors import DeviceError, DeviceRefused
from drivers.health import Health
from drivers.latch import Latching

AXES = ("x", "y", "z", "yaw")


@dataclass(frozen=True)
class Pose:
    x: float
    y: float
    z: float
    yaw: float = 0.0

    def as_tuple(self) -> tuple[float, float, float, float]:
        return (self.x, self.y, self.z, self.yaw)


@dataclass(frozen=True)
class MotionLimits:
    """Per-axis limits: speed m/s (yaw rad/s), acceleration m/s^2 (rad/s^2)."""

    v_xy: float = 2.0
    a_xy: float = 10.0
    v_z: float = 1.5
    a_z: float = 10.0
    v_yaw: float = 6.0
    a_yaw: float = 30.0

    def axis(self, ax: str) -> tuple[float, float]:
        """(speed, acceleration) of axis ``ax``."""
        return {"x": (self.v_xy, self.a_xy), "y": (self.v_xy, self.a_xy),
                "z": (self.v_z, self.a_z), "yaw": (self.v_yaw, self.a_yaw)}[ax]


@dataclass(frozen=True)
class Travel:
    """Software travel limits per axis, (min, max) in m (yaw: rad), gantry frame."""

    x: tuple[float, float] = (-0.2, 1.7)
    y: tuple[float, float] = (-0.1, 1.5)
    z: tuple[float, float] = (0.0, 0.8)
    yaw: tuple[float, float] = (-math.pi, math.pi)

    def __post_init__(self) -> None:
        for ax in AXES:
            lo, hi = (float(v) for v in getattr(self, ax))
            if not (math.isfinite(lo) and math.isfinite(hi) and lo < hi):
                raise ValueError(f"travel.{ax} must be [min, max] with min < max, finite, "
                                 f"got {getattr(self, ax)}")
            object.__setattr__(self, ax, (lo, hi))

    @classmethod
    def of(cls, value: Travel | dict | None) -> Travel | None:
        """A Travel from a Travel, a mapping axis -> (min, max) or None."""
        if value is None or isinstance(value, Travel):
            return value
        return cls(**{ax: tuple(v) for ax, v in dict(value).items()})

    def violation(self, pose: Pose) -> tuple[str, float, float, float] | None:
        """The first axis of ``pose`` outside travel as (axis, value, min, max), or None."""
        for ax, v in zip(AXES, pose.as_tuple(), strict=True):
            lo, hi = getattr(self, ax)
            if not lo <= v <= hi:
                return ax, v, lo, hi
        return None

    def contains(self, pose: Pose) -> bool:
        return self.violation(pose) is None


class Motion:
    """A queued path on its way (``Gantry.queue``): ``targets`` the waypoint poses,
    ``arrivals`` the predicted times (s after the queue call) at each; ``wait(i)``
    returns the reached pose of waypoint ``i`` (default: the last) or raises what
    ended the path (a stop, a fault, a timeout). Queueing and waiting are two
    calls, so a caller can act on the predictions before the gantry gets there.

    The backend runs the path in ``task`` and calls ``arrived(pose)`` as each
    waypoint is reached (or passed, blended)."""

    def __init__(self, targets: tuple[Pose, ...], arrivals: tuple[float, ...]) -> None:
        import asyncio

        self.targets, self.arrivals = tuple(targets), tuple(arrivals)
        self.reached: list[Pose] = []
        self.task: asyncio.Future | None = None
        self.halt = None
        """The gantry's ``halt`` (set by ``Gantry.queue``): what ``cancel`` stops it with."""
        self._halting: asyncio.Future | None = None
        self._changed = asyncio.Event()

    def start(self, coro) -> Motion:
        import asyncio

        self.task = asyncio.ensure_future(coro)
        self.task.add_done_callback(lambda _t: self._changed.set())
        self.task.add_done_callback(lambda t: t.cancelled() or t.exception())  # retrieved
        return self

    def arrived(self, pose: Pose) -> None:
        self.reached.append(pose)
        self._changed.set()

    @property
    def duration(self) -> float:
        return self.arrivals[-1] if self.arrivals else 0.0

    def done(self) -> bool:
        return self.task is not None and self.task.done()

    async def wait(self, index: int = -1) -> Pose:
        """Wait until waypoint ``index`` is reached (it may have been passed, blended)."""
        n = len(self.targets)
        if not -n <= index < n:
            raise IndexError(f"waypoint {index} of a path of {n}")
        i = index % n
        while len(self.reached) <= i:
            if self.task is None:
                raise RuntimeError("motion not started")
            if self.task.done():
                self.task.result()                     # raises what ended the path
                if len(self.reached) <= i:
                    raise RuntimeError(f"path ended after {len(self.reached)} of {n} "
                                       "waypoints")
                break
            self._changed.clear()
            await self._changed.wait()
        return self.reached[i]

    def cancel(self) -> None:
        """End the path: its task is cancelled and, if it was still running, the
        gantry halted (without a latch), so nothing of it goes on moving."""
        import asyncio

        if self.task is None or self.task.done():
            return
        self.task.cancel()
        if self.halt is not None and self._halting is None:
            self._halting = asyncio.ensure_future(self.halt())
            self._halting.add_done_callback(lambda t: t.cancelled() or t.exception())


class Gantry(Latching, abc.ABC):
    """A 4-axis gantry. Backends set ``name``, ``limits`` and ``travel`` and
    implement ``connect``, ``_home``, ``_move_to``, ``_halt``, ``pose``,
    ``homed`` and ``health``."""

    name: str = "gantry"
    limits: MotionLimits = MotionLimits()
    travel: Travel | None = None
    """Software travel limits; None only for a backend whose device enforces its
    own (every backend in this project sets one)."""

    @abc.abstractmethod
    async def connect(self) -> None: ...

    async def reset(self, timeout: float = 5.0) -> None:
        """Clear a device fault (reconnect, re-enable); keeps the latch."""
        await self.connect()

    # -- the shared contract -------------------------------------------------------
    def check_target(self, pose: Pose) -> None:
        """Refuse a pose that is not finite (ValueError) or outside travel
        (DeviceRefused naming the axis, the target and the limit)."""
        if not all(math.isfinite(v) for v in pose.as_tuple()):
            raise ValueError(f"{self.name}: pose must be finite, got {pose}")
        bad = self.travel.violation(pose) if self.travel is not None else None
        if bad is not None:
            ax, v, lo, hi = bad
            unit = "rad" if ax == "yaw" else "m"
            raise DeviceRefused(f"{self.name}.{ax}", f"target {ax}={v:.4g} {unit} outside "
                                                     f"travel [{lo:.4g}, {hi:.4g}] {unit}")

    def reachable(self, pose: Pose) -> bool:
        """True if ``pose`` is finite and inside travel (nothing is sent)."""
        try:
            self.check_target(pose)
        except (ValueError, DeviceRefused):
            return False
        return True

    async def home(self, timeout: float = 60.0) -> None:
        """Home all axes; required before moves. Refused while latched."""
        self.latch.check("homing")
        await self._home(timeout)

    async def move_to(self, pose: Pose, speed: float = 1.0, timeout: float = 10.0) -> Pose:
        """Move and wait until the move completes; returns the reached pose.

        ``speed`` scales the configured limits (0 < speed <= 1, ValueError
        otherwise). Refused before anything is sent while latched
        (DeviceLatched), outside travel or unhomed (DeviceRefused). Raises
        DeviceTimeout if not done within ``timeout`` s, DeviceFault on a
        drive fault; ``stop()`` from another task ends it with DeviceError.
        """
        self.latch.check(f"move to {pose}")
        if not (isinstance(speed, int | float) and 0.0 < speed <= 1.0):
            raise ValueError(f"{self.name}: speed scale must be in (0, 1], got {speed}")
        self.check_target(pose)
        if not self.homed:
            raise DeviceRefused(self.name, "not homed: call home() first")
        return await self._move_to(pose, float(speed), timeout)

    async def queue(self, waypoints, speed: float = 1.0, timeout: float = 10.0) -> Motion:
        """Queue a path of waypoints (``drivers.gantry.path.Waypoint`` or ``Pose``;
        a waypoint's ``blend`` m is its zone: it is passed, not stopped at) and return
        at once with its ``Motion``. The same checks as ``move_to`` run on every
        waypoint before anything is sent; ``timeout`` s bounds each waypoint beyond
        its predicted arrival; ``stop()`` and ``halt()`` empty the queue (the waits
        raise), also one that comes before the path has begun; ``Motion.cancel()``
        halts the gantry if the path is still running."""
        from drivers.gantry.path import Waypoint

        self.latch.check("path")
        stops = self.stop_count             # a stop or halt from here on ends the path
        if not (isinstance(speed, int | float) and 0.0 < speed <= 1.0):
            raise ValueError(f"{self.name}: speed scale must be in (0, 1], got {speed}")
        if not (isinstance(timeout, int | float) and math.isfinite(timeout) and timeout > 0):
            raise ValueError(f"{self.name}: path timeout must be a finite time > 0 s, "
                             f"got {timeout}")
        wps = [w if isinstance(w, Waypoint) else Waypoint(w) for w in waypoints]
        if not wps:
            raise ValueError(f"{self.name}: a path needs at least one waypoint")
        for w in wps:
            self.check_target(w.pose)
        if not self.homed:
            raise DeviceRefused(self.name, "not homed: call home() first")
        motion = await self._queue(wps, float(speed), float(timeout), stops)
        motion.halt = self.halt
        return motion

    def predict(self, start: Pose, waypoints, speed: float = 1.0) -> tuple[float, ...]:
        """Arrival times (s from the start) at each waypoint of a path from
        ``start`` as ``queue`` would predict them, without sending anything
        (conveyor tracking shifts each target by the belt travel until its
        arrival). Default: the host planner (``drivers.gantry.path``); a backend
        whose controller plans its own way predicts by that."""
        from drivers.gantry.path import plan_path

        return tuple(plan_path(start, waypoints, self.limits, speed).arrivals)

    async def _queue(self, waypoints, speed: float, timeout: float, stops: int) -> Motion:
        """Send the checked path (see ``queue``); ``stops``: the ``stop_count`` when
        it was queued (a stop or halt since then ends it, sending nothing more).
        Backends without blending: the waypoints one after the other, each a
        ``_move_to`` (stopped at), in a task; arrivals predicted rest to rest."""
        from drivers.gantry.path import plan_path

        here = await self.pose()
        plan = plan_path(here, [w.pose for w in waypoints], self.limits, speed)
        motion = Motion(tuple(w.pose for w in waypoints), plan.arrivals)

        async def run() -> None:
            for w in waypoints:
                if self.stop_count != stops:
                    raise DeviceError(self.name, f"path stopped ({self.latch.reason})")
                self.latch.check(f"move to {w.pose}")
                motion.arrived(await self._move_to(w.pose, speed, timeout))

        return motion.start(run())

    # -- backend hooks ---------------------------------------------------------------
    @abc.abstractmethod
    async def _home(self, timeout: float) -> None: ...

    @abc.abstractmethod
    async def _move_to(self, pose: Pose, speed: float, timeout: float) -> Pose:
        """Send the checked move and wait for it (see ``move_to``)."""

    @abc.abstractmethod
    async def pose(self) -> Pose: ...

    @property
    @abc.abstractmethod
    def homed(self) -> bool: ...

    @abc.abstractmethod
    def health(self) -> Health: ...

    async def close(self) -> None:
        """Release the device."""
