"""The picking state machine: one pick, from frame to verdict.

wait for material -> capture -> plan -> approach -> descend -> close ->
lift -> verify -> throw -> record. A slip seen by the opening sensor during
lift or throw aborts the pick and labels it a failure. Every phase has a
timeout on the daemon's clock; all motion goes through the driver
interfaces, so the same code drives the sim and a real cell.

Conveyor tracking: a frame is paired with the belt encoder at capture; each
motion target is shifted along +x by the belt travel from capture until the
gripper gets there (predicted from the belt speed and the move time). A
handle whose predicted grasp pose lies outside the gantry's travel is not
attempted ("out_of_reach"); a tracked target that drifts out of travel
during the pick is clamped to it, never sent as it is.

Stopping: the picker is a job's body. A safe stop latches the devices
(every later command is refused) and cancels the task running ``pick`` at
whatever phase it is in; ``abort()`` cancels the release still opening the
fingers.
"""

from __future__ import annotations

import asyncio
import enum
import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from drivers.gantry.base import MotionLimits, Pose
from drivers.gripper.geometry import FingerGeometry
from zenpickd.logs import get_logger

log = get_logger("zenpickd.picking")


class Phase(enum.Enum):
    WAIT = "wait_for_material"
    CAPTURE = "capture"
    PLAN = "plan"
    APPROACH = "approach"
    DESCEND = "descend"
    CLOSE = "close"
    LIFT = "lift"
    VERIFY = "verify"
    THROW = "throw"
    RECORD = "record"


class PhaseTimeout(Exception):
    """A phase did not finish within its timeout."""

    def __init__(self, phase: Phase, timeout: float) -> None:
        super().__init__(f"pick phase {phase.value} exceeded {timeout:g} s")
        self.phase = phase


@dataclass
class PickSettings:
    """The numbers of one pick (metres, seconds); see ``PickingConfig``."""

    safe_z: float = 0.45
    approach_clearance: float = 0.0
    """A stop this far above the handle before the descent (m); 0 = none."""
    lift_height: float = 0.40
    chute: tuple[float, float, float] = (0.75, 1.3, 0.45)
    slip_opening: float = 0.012
    phase_timeout: float = 10.0
    z_min: float = 0.0
    """Lowest gantry z (m): the closed tips at the belt surface."""
    release_dwell: float = 0.1
    """Wait at the chute after the release command before leaving (s); the
    fingers go on opening during the next approach."""
    watch_period: float = 0.05
    """Opening-sensor period while carrying to the chute (s)."""
    blend: float = 0.05
    """Zone radius (m) of the corners the gantry passes without stopping: the
    climb into the travel, the lift into the carry, and the approach into the
    descent when the fingers are already open (0: stop at every corner)."""
    prefetch: bool = True
    """Capture and plan the next pick while carrying, once the gripper has left
    the camera's working area."""
    view: tuple[float, float, float, float] | None = None
    """The working area the camera sees (x0, x1, y0, y1, m): the next frame is
    taken once the gripper hides no part of it from the camera (the calibrated
    camera's rays, ``zenpickd.perception.view``); without a calibrated camera,
    once the gripper is ``view_margin`` m outside it."""
    view_margin: float = 0.12
    max_frame_age: float = 1.5
    """A prefetched plan whose frame is older than this (s) is planned again."""
    replan_radius: float = 0.15
    """A prefetched handle this close (m) to the last grasp is planned again (the
    last pick disturbed the pile there)."""
    finger_speed: float = 0.5
    """The slowest the opening changes (m/s): whether the fingers are open before
    a blended descent begins is predicted with it (with a margin)."""
    follow_pile: bool = True
    """Over the grid, approach at the pile's height under the path plus
    ``pile_clearance`` instead of ``safe_z`` (outside the grid: ``safe_z``)."""
    pile_clearance: float = 0.08
    """Height (m) the gantry's closed tips keep over the highest cell under the
    approach's footprint (shadows count at their highest possible height)."""
    pile_margin: float = 0.05
    """Added to the open gripper's footprint radius (m) where the heightmap under
    the approach is read (the belt's travel during the approach, noise)."""
    chute_mouth: tuple[float, float, float, float] | None = None
    """The chute's mouth (x0, x1, y0, y1, m): released over its point nearest the
    grasp, ``chute_margin`` inside its edges (None: over ``chute``)."""
    chute_margin: float = 0.15
    release_gap: float = 0.05
    """Without the next handle's opening, the release opens this much wider (m)
    than the fingers closed on the object."""
    memory_size: int = 0
    """Failed grasps remembered (``zenpickd.perception.memory``; 0: none)."""
    memory_s: float = 30.0


@dataclass
class PickResult:
    """What one call of ``Picker.pick`` did.

    verdict: "success" | "failure" (attempted; the label) | "nothing" (no
    handle worth picking; no attempt made).
    """

    verdict: str
    reason: str
    handle: dict[str, float] | None = None
    score: float | None = None
    model_version: int | None = None
    phases: dict[str, float] = field(default_factory=dict)
    plan: Any = None
    encoder_at_capture: float = 0.0
    attempt_id: int | None = None
    bad_frame: bool = False
    """The frame failed the frame check: nothing was planned, nothing is stored."""
    prefetched: bool = False
    """The decision was captured and planned during the last carry."""

    @property
    def attempted(self) -> bool:
        return self.verdict in ("success", "failure")


@dataclass
class _Decision:
    """A captured and planned frame: its plan, the encoder at capture, when it was
    captured (clock s), the wall time its capture and plan took, and the clock
    time the computing began (to charge only what no motion overlapped)."""

    plan: Any
    enc0: float
    t_frame: float
    wall: float
    t_begin: float
    model_version: int | None
    bad: PickResult | None = None


def move_time(a: Pose, b: Pose, lim: MotionLimits) -> float:
    """Minimal rest-to-rest time of a synchronised move (s), trapezoid per axis."""

    def t(d: float, v: float, acc: float) -> float:
        d = abs(d)
        if d == 0:
            return 0.0
        return 2 * math.sqrt(d / acc) if d <= v * v / acc else d / v + v / acc

    dyaw = abs(_wrap(b.yaw - a.yaw))
    return max(
        t(b.x - a.x, lim.v_xy, lim.a_xy),
        t(b.y - a.y, lim.v_xy, lim.a_xy),
        t(b.z - a.z, lim.v_z, lim.a_z),
        t(dyaw, lim.v_yaw, lim.a_yaw),
    )


def _log_release_error(task: asyncio.Task) -> None:
    """A release that failed with nobody awaiting it (picking stopped) is logged;
    the next approach awaits it and raises the error itself."""
    if not task.cancelled() and task.exception() is not None:
        log.warning("release_failed", error=str(task.exception()))


def _first_error(eg: BaseExceptionGroup) -> BaseException:
    """The error a task group ended with (a device's error first): one cause, as a
    single awaited call would raise it."""
    from drivers.errors import DeviceError

    flat: list[BaseException] = []

    def walk(e: BaseException) -> None:
        if isinstance(e, BaseExceptionGroup):
            for x in e.exceptions:
                walk(x)
        else:
            flat.append(e)

    walk(eg)
    return next((e for e in flat if isinstance(e, DeviceError)), flat[0])


def _wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def gripper_yaw(angle: float, current: float) -> float:
    """The yaw that realises closing direction ``angle``: the gripper is
    symmetric, so angle and angle + pi are the same grasp; take the nearer."""
    cands = [angle + k * math.pi for k in range(-2, 3)]
    cands = [c for c in cands if -math.pi <= c <= math.pi] or cands
    return min(cands, key=lambda c: abs(c - current))


class Picker:
    """Runs picks through the driver interfaces.

    planner: has ``plan(depth, model, rng) -> Plan`` (``zenpickd.perception.pipeline``).
    model_slot: has ``current()`` -> model or None (``zenpickd.learning.model``).
    """

    def __init__(self, *, camera, gantry, gripper, plc, clock, planner, model_slot,
                 geometry: FingerGeometry, limits: MotionLimits, settings: PickSettings,
                 rng: np.random.Generator, executor=None, frame_limits=None) -> None:
        self.camera, self.gantry, self.gripper, self.plc = camera, gantry, gripper, plc
        self.clock, self.planner, self.model_slot = clock, planner, model_slot
        self.geometry, self.limits, self.s = geometry, limits, settings
        self.rng, self.executor = rng, executor
        self.frame_limits = frame_limits
        """``perception.frames.FrameLimits`` every frame is checked against (None: none)."""
        self.phase: Phase = Phase.WAIT
        self.on_phase: list = []
        """Callables ``f(phase)`` run as each phase begins (tests inject faults there)."""
        self.belt_speed = 0.0
        self._opening: asyncio.Task | None = None   # release still opening the fingers
        self._prefetch: asyncio.Task | None = None  # the next decision, made in the carry
        self._release_width: float | None = None
        self._last_grasp: tuple[float, float, float] | None = None   # (x, y, encoder)
        from zenpickd.perception.memory import FailureMemory

        self.memory = FailureMemory(settings.memory_size, settings.memory_s)

    # -- phases -----------------------------------------------------------
    async def _timed(self, phase: Phase, coro, phases: dict[str, float]):
        self.phase = phase
        for fn in list(self.on_phase):
            fn(phase)
        t0 = self.clock.now()
        try:
            # the drivers enforce phase_timeout on their own clock; this wall
            # bound only catches a driver that does not return at all. In this task,
            # not wait_for's: a cancel that meets the phase's own error loses neither
            async with asyncio.timeout(self.s.phase_timeout * 20 + 30):
                return await coro
        except TimeoutError:
            raise PhaseTimeout(phase, self.s.phase_timeout) from None
        finally:
            phases[phase.value] = phases.get(phase.value, 0.0) + (self.clock.now() - t0)

    async def _move(self, pose: Pose) -> Pose:
        return await self.gantry.move_to(pose, timeout=self.s.phase_timeout)

    async def _tracked(self, x: float, y: float, z: float, yaw: float, enc0: float,
                       here: Pose | None = None) -> Pose:
        """Where (x, y, z) will be when the gantry gets there: shifted by the belt
        travel since the capture plus the move's predicted time at belt speed."""
        here = here or await self.gantry.pose()
        travel = (await self.plc.belt_position()) - enc0
        target = Pose(x + travel, y, z, yaw)
        if self.belt_speed > 0:
            for _ in range(2):  # predict where the handle is when we arrive
                dt = move_time(here, target, self.limits)
                target = Pose(x + travel + self.belt_speed * dt, y, z, yaw)
        return target

    async def _track(self, x: float, y: float, z: float, yaw: float, enc0: float) -> Pose:
        """Move to (x, y, z) shifted by the belt travel since the capture, clamped
        to the gantry's travel."""
        target = await self._tracked(x, y, z, yaw, enc0)
        return await self._move(self._clamp(target))

    def _clamp(self, p: Pose) -> Pose:
        """``p`` inside the gantry's travel: a tracked target drifting out (logged),
        or a pose built from a readback a hair past a limit (encoder rounding)."""
        tr = getattr(self.gantry, "travel", None)
        if tr is None or tr.contains(p):
            return p
        v = [min(max(c, lo), hi) for c, (lo, hi) in
             zip(p.as_tuple(), (tr.x, tr.y, tr.z, tr.yaw), strict=True)]
        if max(abs(a - b) for a, b in zip(v, p.as_tuple(), strict=True)) > 1e-4:
            log.warning("tracked_target_clamped", target=[round(c, 4) for c in p.as_tuple()],
                        clamped=[round(c, 4) for c in v])
        return Pose(*v)

    def abort(self) -> None:
        """Cancel the release still opening the fingers (a safe stop opens nothing)
        and a decision being made in the background."""
        task, self._opening = self._opening, None
        if task is not None and not task.done():
            task.cancel()
        self.drop_prefetch()

    def drop_prefetch(self) -> None:
        task, self._prefetch = self._prefetch, None
        if task is not None and not task.done():
            task.cancel()

    # -- deciding ---------------------------------------------------------------------
    async def _decide(self, phases: dict[str, float]) -> _Decision:
        """Capture (paired with the encoder), check the frame, plan (off the loop)."""
        w0, t_begin = time.perf_counter(), self.clock.now()
        enc_before = await self.plc.belt_position()
        frame = await self._timed(Phase.CAPTURE,
                                  self.camera.capture(timeout=self.s.phase_timeout), phases)
        enc0 = 0.5 * (enc_before + await self.plc.belt_position())
        t_frame = self.clock.now()
        depth = frame.depth
        if self.frame_limits is not None:
            from zenpickd.perception.frames import check_frame

            check = check_frame(depth, self.frame_limits)
            if not check.ok:
                bad = PickResult("nothing", f"bad_frame: {check.reason}", phases=phases,
                                 encoder_at_capture=enc0, bad_frame=True)
                return _Decision(None, enc0, t_frame, time.perf_counter() - w0, t_begin,
                                 None, bad)
            depth = check.depth
        model = self.model_slot.current() if self.model_slot is not None else None
        loop = asyncio.get_running_loop()
        w1 = time.perf_counter()
        plan = await self._timed(
            Phase.PLAN,
            loop.run_in_executor(self.executor, self._planning(enc0), depth, model, self.rng),
            phases)
        phases["plan_wall"] = time.perf_counter() - w1
        unknown = getattr(plan, "unknown", None)
        if self.frame_limits is not None and unknown is not None:
            from zenpickd.perception.frames import heightmap_check

            why = heightmap_check(unknown, self.frame_limits)
            if why:
                bad = PickResult("nothing", f"bad_frame: {why}", phases=phases,
                                 encoder_at_capture=enc0, bad_frame=True)
                return _Decision(None, enc0, t_frame, time.perf_counter() - w0, t_begin,
                                 None, bad)
        return _Decision(plan, enc0, t_frame, time.perf_counter() - w0, t_begin,
                         getattr(model, "version", None))
    def _start_prefetch(self) -> None:
        if self.s.prefetch and self._prefetch is None:
            self._prefetch = asyncio.ensure_future(self._decide({}))

    async def _take_prefetch(self) -> _Decision | None:
        """The decision made during the last carry, if it is still good: its frame
        fresh, its handle away from the last grasp; None otherwise."""
        task, self._prefetch = self._prefetch, None
        if task is None:
            return None
        if task.cancelled():                # dropped (a pause, a stop): plan afresh
            return None
        try:
            dec = await task
        except asyncio.CancelledError:
            if task.cancelled() and not asyncio.current_task().cancelling():
                return None                 # the decision was dropped, not this pick
            raise
        except Exception as err:            # a device error surfaces in the fresh capture
            log.warning("prefetch_failed", error=str(err))
            return None
        age = self.clock.now() - dec.t_frame
        if age > self.s.max_frame_age:
            log.info("prefetch_stale", age_s=round(age, 3))
            return None
        chosen = None if dec.plan is None else dec.plan.chosen
        if chosen is not None and self._last_grasp is not None:
            lx, ly, lenc = self._last_grasp
            lx += dec.enc0 - lenc           # the last grasp where the belt had it at capture
            if math.hypot(chosen["x"] - lx, chosen["y"] - ly) < self.s.replan_radius:
                log.info("prefetch_disturbed", x=round(chosen["x"], 3), y=round(chosen["y"], 3))
                return None
        return dec

    async def pick(self) -> PickResult:
        """One pick cycle; raises driver errors (DeviceError) for the supervisor."""
        phases: dict[str, float] = {}
        cycle_t0 = self.clock.now()
        dec = await self._take_prefetch()
        cost = getattr(self.clock, "compute_time", lambda w: w)
        if dec is not None:
            # the computing overlapped the carry: charge only what the motion did not cover
            overlap = max(0.0, self.clock.now() - dec.t_begin)
            phases["charged"] = max(0.0, cost(dec.wall) - overlap)
            phases["prefetched"] = 1.0
        else:
            dec = await self._decide(phases)
            phases["charged"] = cost(dec.wall)
        phases["compute_wall"] = dec.wall
        await self._charge(phases["charged"])
        if dec.bad is not None:
            return dec.bad
        plan, enc0, version = dec.plan, dec.enc0, dec.model_version
        choice = plan.choice
        if choice.index is None:
            return PickResult("nothing", choice.reason, phases=phases, plan=plan,
                              model_version=version, encoder_at_capture=enc0)
        h = dict(plan.chosen)
        score = None if choice.score is None else float(choice.score)
        res = PickResult("failure", "", handle=h, score=score, model_version=version,
                         phases=phases, plan=plan, encoder_at_capture=enc0,
                         prefetched="prefetched" in phases)
        s = self.s
        here = await self.gantry.pose()
        yaw = gripper_yaw(h["angle"], here.yaw)
        open_w = min(h["opening"] + h["extra"], self.geometry.max_opening)
        # gantry z is the closed-tip height; at contact the tips (opening w)
        # sit at the handle height
        z_grip = max(s.z_min, h["z"] - float(self.geometry.lift(h["opening"])))
        # blend the descent into the approach only if the fingers will be at open_w
        # before it begins, predicted at finger_speed with a 0.1 s margin: the
        # release still opening them goes on to its width first, then they move to
        # open_w while the gantry travels
        sensed = await self.gripper.opening()
        v = max(s.finger_speed, 1e-3)
        releasing = self._opening is not None and not self._opening.done()
        if releasing:
            w_rel = self._release_width
            to_go = (abs(w_rel - sensed) + abs(w_rel - open_w)) / v
        else:
            to_go = abs(sensed - open_w) / v
        at_width = not releasing and abs(sensed - open_w) <= 0.005
        # the widest the fingers are on the way: the footprint the approach must clear;
        # the descent begins over the pile as early as it clears it, else s.blend
        # before the travel's end, else after it (and always after it at blend 0)
        span = max(open_w, sensed, (self._release_width or 0.0) if releasing else 0.0)
        travel = (await self.plc.belt_position()) - enc0
        zones = ([self._pile_zone(plan, h, here, yaw, travel, z_grip, span), s.blend]
                 if s.blend > 0 else [])
        fingers_open = False
        for zone in sorted({z for z in zones if z > 0.0}, reverse=True):
            approach, descend, t_zone = await self._approach_path(h, here, yaw, z_grip, travel,
                                                                  zone)
            if at_width or to_go + 0.1 <= t_zone:
                fingers_open = True
                break
        if not fingers_open:
            approach, descend, _ = await self._approach_path(h, here, yaw, z_grip, travel, 0.0)
        # where the gantry would get each target: out of travel is no attempt
        reach = getattr(self.gantry, "reachable", None)
        if reach is not None and not all(reach(w.pose) for w in approach + descend):
            return PickResult("nothing", "out_of_reach", handle=h, score=score, phases=phases,
                              plan=plan, model_version=version, encoder_at_capture=enc0)
        if fingers_open:
            # one path: the descent flows out of the approach, the fingers moving to
            # open_w on the way (done before the descent begins, by the prediction)
            motion = await self.gantry.queue(approach + descend, timeout=s.phase_timeout)
            opening = None if at_width else asyncio.ensure_future(self._open(open_w))
            if opening is not None:         # a gripper error stops the path at once
                opening.add_done_callback(
                    lambda t: None if t.cancelled() or t.exception() is None
                    else motion.cancel())

            async def leg(i: int) -> None:
                try:
                    await motion.wait(i)
                except BaseException:       # the path ended by a gripper error: that one
                    if (opening is not None and opening.done() and not opening.cancelled()
                            and opening.exception() is not None):
                        raise opening.exception() from None
                    raise

            async def down() -> None:
                await leg(-1)
                # the fingers' commands must be done, their errors seen, before the
                # close: one command to the gripper at a time
                if opening is not None:
                    await opening
                await self.settle_release()

            try:
                await self._timed(Phase.APPROACH, leg(len(approach) - 1), phases)
                await self._timed(Phase.DESCEND, down(), phases)
            except BaseException:
                motion.cancel()             # halted, not left running
                if opening is not None and not opening.done():
                    opening.cancel()
                raise
        else:
            async def go() -> None:
                m = await self.gantry.queue(approach, timeout=s.phase_timeout)
                try:
                    async with asyncio.TaskGroup() as tg:   # the fingers open on the way
                        tg.create_task(m.wait())
                        tg.create_task(self._open(open_w))
                except BaseException as err:
                    m.cancel()              # halted, not left running
                    if isinstance(err, ExceptionGroup):
                        raise _first_error(err) from None
                    raise

            await self._timed(Phase.APPROACH, go(), phases)
            await self._timed(Phase.DESCEND, self._track(h["x"], h["y"], z_grip, yaw, enc0),
                              phases)
        closed = await self._timed(Phase.CLOSE,
                                   self.gripper.set_opening(0.0, timeout=s.phase_timeout), phases)
        grasped = await self.gantry.pose()
        self._last_grasp = (grasped.x, grasped.y, await self.plc.belt_position())
        if closed < s.slip_opening:
            res.reason = "closed_on_nothing"
            self.memory.add(*self._last_grasp, self.clock.now())
            await self._timed(Phase.LIFT, self._lift(), phases)
        else:
            verdict = await self._carry(res, phases, closed)
            res.verdict, res.reason = verdict
            if res.verdict == "failure":
                self.memory.add(*self._last_grasp, self.clock.now())
        phases["cycle"] = self.clock.now() - cycle_t0
        return res

    async def _charge(self, dt: float) -> None:
        charge = getattr(self.clock, "charge", None)
        if charge is not None and dt > 0:
            await charge(dt)

    async def _approach_path(self, h, here: Pose, yaw: float, z_grip: float, travel: float,
                             zone: float):
        """(approach waypoints, descent waypoints, when the descent begins s from
        now): the descent begins ``zone`` m (x-y) before the travel ends (0: after
        it). Tracked: the targets over the handle shifted by ``travel`` (the belt's
        since capture, m) plus the belt speed times the grasp's arrival as the gantry
        predicts it (``Gantry.predict``: a controller with its own look-ahead
        predicts by that)."""
        from drivers.gantry.path import Waypoint, plan_path

        s = self.s
        fixed: list[tuple[Pose, float, bool]] = []          # (pose, blend, tracked)
        if here.z < s.safe_z - 1e-3:
            fixed.append((self._clamp(Pose(here.x, here.y, s.safe_z, here.yaw)), s.blend, False))
        fixed.append((Pose(h["x"], h["y"], s.safe_z, yaw), zone, True))
        if s.approach_clearance > 0:
            z_pre = min(max(z_grip, h["z"]) + s.approach_clearance, s.safe_z)
            fixed.append((Pose(h["x"], h["y"], z_pre, yaw), 0.0, True))
        n_approach = len(fixed)
        fixed.append((Pose(h["x"], h["y"], z_grip, yaw), 0.0, True))
        arrivals = [0.0] * len(fixed)
        predict = getattr(self.gantry, "predict", None)
        # predict where the handle is when the tips get there: every waypoint over it
        # at that x, so the descent is straight down (no x to share with the travel,
        # the zone overlaps them freely); the handle moves a few mm meanwhile
        for _ in range(3):
            wps = [Waypoint(Pose(p.x + ((travel + self.belt_speed * arrivals[-1])
                                        if tracked else 0.0), p.y, p.z, p.yaw), b)
                   for p, b, tracked in fixed]
            if self.belt_speed <= 0:
                break
            arrivals = (list(predict(here, wps)) if predict is not None
                        else list(plan_path(here, wps, self.limits).arrivals))
        # when the descent begins (s from now): the host plan's descent segment start
        # (conservative: the zone ends the approach later)
        descent = plan_path(here, wps, self.limits).segments[n_approach]
        return wps[:n_approach], wps[n_approach:], descent.t0

    def _planning(self, enc0: float):
        """The planner's ``plan``, given the remembered failed spots where the
        frame captured at encoder ``enc0`` sees them (when there are any)."""
        spots = self.memory.spots(enc0, self.clock.now())
        if not len(spots):
            return self.planner.plan
        return functools.partial(self.planner.plan, avoid=spots)

    def _pile_zone(self, plan, h, here: Pose, yaw: float, travel: float, z_grip: float,
                   span: float) -> float:
        """How far (m, x-y) before the handle the descent may begin: from there on
        the gripper's footprint (its fingers ``span`` m apart at most) covers only
        grid cells, each ``pile_clearance`` under the descending tips until they
        are over the handle, and no cell off the grid or as high as the travel
        height (heights in the frame at capture: the gantry's x less the belt
        travel). 0 without a heightmap or ``follow_pile``."""
        from drivers.gantry.path import plan_path

        s = self.s
        grid = getattr(self.planner, "grid", None)
        hm = getattr(plan, "heightmap", None)
        if not s.follow_pile or grid is None or hm is None:
            return 0.0
        from zenpickd.perception.clearance import descent_over

        g = self.geometry
        a = (here.x - travel, here.y)
        b = (h["x"], h["y"])
        radius = max(span / 2 + g.finger_thickness, g.finger_width / 2) + s.pile_margin
        d = descent_over(hm, grid, a, b, radius, s.safe_z - s.pile_clearance)
        if d.entry >= 1.0:
            return 0.0
        r_entry = (1.0 - d.entry) * math.hypot(b[0] - a[0], b[1] - a[1])
        z_over = d.top + s.pile_clearance          # the tips stay over this until over b
        if z_over >= s.safe_z:
            return 0.0
        # the drop's time to z_over, and how far the travel has left for that long
        above = Pose(h["x"] + travel, h["y"], s.safe_z, yaw)
        drop = plan_path(above, [Pose(above.x, above.y, z_grip, yaw)], self.limits)
        lo, hi = 0.0, drop.duration
        for _ in range(30):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if drop.pose(mid).z >= z_over else (lo, mid)
        start = here if here.z >= s.safe_z - 1e-3 else Pose(here.x, here.y, s.safe_z, here.yaw)
        go = plan_path(start, [above], self.limits)
        p = go.pose(max(0.0, go.duration - lo))
        r_clear = math.hypot(above.x - p.x, above.y - p.y)
        return max(0.0, min(r_entry, r_clear))

    async def _lift(self) -> None:
        p = await self.gantry.pose()
        await self._move(self._clamp(Pose(p.x, p.y, max(self.s.lift_height, p.z), p.yaw)))

    async def _open(self, opening: float) -> float:
        """Set the opening, after any release still in progress."""
        await self.settle_release()
        return await self.gripper.set_opening(opening, timeout=self.s.phase_timeout)

    async def settle_release(self) -> None:
        """Wait for the last release to finish opening (its errors surface here)."""
        task, self._opening = self._opening, None
        if task is not None:
            await task

    def _out_of_view(self, p: Pose) -> bool:
        v, m = self.s.view, self.s.view_margin
        if v is None:
            return False
        calib = getattr(self.planner, "calib", None)
        centre = getattr(calib, "camera_centre", None)
        if centre is not None:
            from zenpickd.perception.view import hides_the_grid

            return not hides_the_grid(centre(), v, (p.x, p.y, p.z))
        x0, x1, y0, y1 = v
        return p.x < x0 - m or p.x > x1 + m or p.y < y0 - m or p.y > y1 + m

    async def _watch(self, motion, index: int, lowest: list[float]) -> None:
        """Until waypoint ``index`` is reached: read the opening every ``watch_period``
        s (``lowest[0]`` keeps the least) and start the next decision once the
        gripper is out of the camera's view."""
        while len(motion.reached) <= index and not motion.done():
            lowest[0] = min(lowest[0], await self.gripper.opening())
            if self._prefetch is None and self._out_of_view(await self.gantry.pose()):
                self._start_prefetch()
            await self.clock.sleep(self.s.watch_period)
        await motion.wait(index)

    async def _carry(self, res: PickResult, phases: dict[str, float],
                     closed: float) -> tuple[str, str]:
        """The lift flows into the carry to the chute (one path), the opening sensor
        watched all the way: below ``slip_opening`` the object slipped (the path
        just finishes). The next decision starts once the gripper has left the
        camera's view. Released at the chute either way: the fingers open (to the
        next handle's opening when it is known and wide enough to let go) and the
        gantry leaves after ``release_dwell`` s while they go on opening."""
        from drivers.gantry.path import Waypoint

        s = self.s
        p = await self.gantry.pose()
        lift = self._clamp(Pose(p.x, p.y, max(s.lift_height, p.z), p.yaw))
        cx, cy = self.release_point(p.x, p.y)
        chute = self._clamp(Pose(cx, cy, max(s.chute[2], lift.z), p.yaw))
        motion = await self.gantry.queue([Waypoint(lift, s.blend), chute],
                                         timeout=s.phase_timeout)
        lowest = [math.inf]
        try:
            await self._timed(Phase.LIFT, self._watch(motion, 0, lowest), phases)
            w = await self._timed(Phase.VERIFY, self.gripper.opening(), phases)
            in_lift = min(lowest[0], w) < s.slip_opening
            await self._timed(Phase.THROW, self._watch(motion, 1, lowest), phases)
        except BaseException:
            motion.cancel()                 # an error above: halted, not left running
            raise
        lowest[0] = min(lowest[0], await self.gripper.opening())
        self._release(closed)
        await self.clock.sleep(s.release_dwell)
        self._start_prefetch()              # no view given: from the chute
        if in_lift:
            return "failure", "slipped_in_lift"
        if lowest[0] < s.slip_opening:
            return "failure", "slipped_in_throw"
        return "success", "held_to_chute"

    def release_point(self, x: float, y: float) -> tuple[float, float]:
        """Where over the chute to release an object grasped at (x, y) (m): the
        point of the mouth, ``chute_margin`` inside its edges, nearest the grasp
        (the mouth's centre where the margin leaves nothing); ``chute`` without
        a mouth."""
        s = self.s
        if s.chute_mouth is None:
            return s.chute[0], s.chute[1]
        x0, x1, y0, y1 = s.chute_mouth
        m = s.chute_margin
        lo_x, hi_x = (x0 + m, x1 - m) if x1 - x0 > 2 * m else ((x0 + x1) / 2,) * 2
        lo_y, hi_y = (y0 + m, y1 - m) if y1 - y0 > 2 * m else ((y0 + y1) / 2,) * 2
        return min(max(x, lo_x), hi_x), min(max(y, lo_y), hi_y)

    def _release(self, closed: float) -> None:
        """Open the fingers at the chute: to the next handle's opening when the next
        decision is made and it is wide enough to let the held object go, so the
        next approach can descend without waiting for the fingers; else
        ``release_gap`` wider than they closed (enough to let go, and little to
        close again for the next handle)."""
        width = min(closed + self.s.release_gap, self.geometry.max_opening)
        nxt = self._prefetch
        if nxt is not None and nxt.done() and not nxt.cancelled() and nxt.exception() is None:
            dec = nxt.result()
            chosen = None if dec.plan is None else dec.plan.chosen
            if chosen is not None:
                w = min(chosen["opening"] + chosen["extra"], self.geometry.max_opening)
                if w >= closed + 0.03:
                    width = w
        self._release_width = width
        self._opening = asyncio.ensure_future(
            self.gripper.set_opening(width, timeout=self.s.phase_timeout))
        self._opening.add_done_callback(_log_release_error)
