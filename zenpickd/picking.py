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

    @property
    def attempted(self) -> bool:
        return self.verdict in ("success", "failure")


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
        """Cancel the release still opening the fingers (a safe stop opens nothing)."""
        task, self._opening = self._opening, None
        if task is not None and not task.done():
            task.cancel()

    async def pick(self) -> PickResult:
        """One pick cycle; raises driver errors (DeviceError) for the supervisor."""
        phases: dict[str, float] = {}
        cycle_t0 = self.clock.now()
        # capture, paired with the encoder
        enc_before = await self.plc.belt_position()
        frame = await self._timed(Phase.CAPTURE, self.camera.capture(timeout=self.s.phase_timeout),
                                  phases)
        enc0 = 0.5 * (enc_before + await self.plc.belt_position())
        depth = frame.depth
        if self.frame_limits is not None:
            from zenpickd.perception.frames import check_frame

            check = check_frame(depth, self.frame_limits)
            if not check.ok:
                return PickResult("nothing", f"bad_frame: {check.reason}", phases=phases,
                                  encoder_at_capture=enc0, bad_frame=True)
            depth = check.depth
        model = self.model_slot.current() if self.model_slot is not None else None
        loop = asyncio.get_running_loop()
        w0 = time.perf_counter()
        plan = await self._timed(
            Phase.PLAN,
            loop.run_in_executor(self.executor, self.planner.plan, depth, model, self.rng),
            phases,
        )
        plan_wall = time.perf_counter() - w0
        unknown = getattr(plan, "unknown", None)
        if self.frame_limits is not None and unknown is not None:
            from zenpickd.perception.frames import heightmap_check

            why = heightmap_check(unknown, self.frame_limits)
            if why:
                return PickResult("nothing", f"bad_frame: {why}", phases=phases,
                                  encoder_at_capture=enc0, bad_frame=True)
        choice = plan.choice
        version = getattr(model, "version", None)
        if choice.index is None:
            return PickResult("nothing", choice.reason, phases=phases, plan=plan,
                              model_version=version, encoder_at_capture=enc0)
        h = dict(plan.chosen)
        score = None if choice.score is None else float(choice.score)
        res = PickResult("failure", "", handle=h, score=score, model_version=version,
                         phases=phases, plan=plan, encoder_at_capture=enc0)
        s = self.s
        here = await self.gantry.pose()
        yaw = gripper_yaw(h["angle"], here.yaw)
        open_w = min(h["opening"] + h["extra"], self.geometry.max_opening)
        # gantry z is the closed-tip height; at contact the tips (opening w)
        # sit at the handle height
        z_grip = max(s.z_min, h["z"] - float(self.geometry.lift(h["opening"])))
        # the grasp pose when the gantry would get there: out of travel is no attempt
        at_safe = await self._tracked(h["x"], h["y"], s.safe_z, yaw, enc0, here)
        grasp = await self._tracked(h["x"], h["y"], z_grip, yaw, enc0, at_safe)
        reach = getattr(self.gantry, "reachable", None)
        if reach is not None and not (reach(at_safe) and reach(grasp)):
            return PickResult("nothing", "out_of_reach", handle=h, score=score, phases=phases,
                              plan=plan, model_version=version, encoder_at_capture=enc0)

        async def approach():
            # the fingers open while the gantry travels at the safe height
            if here.z < s.safe_z - 1e-3:
                await self._move(self._clamp(Pose(here.x, here.y, s.safe_z, here.yaw)))
            # a task group: if one fails the other is cancelled, none runs on unowned
            try:
                async with asyncio.TaskGroup() as tg:
                    tg.create_task(self._track(h["x"], h["y"], s.safe_z, yaw, enc0))
                    tg.create_task(self._open(open_w))
            except ExceptionGroup as eg:
                raise _first_error(eg) from None
            if s.approach_clearance > 0:
                z_pre = max(z_grip, h["z"]) + s.approach_clearance
                await self._track(h["x"], h["y"], min(z_pre, s.safe_z), yaw, enc0)

        await self._timed(Phase.APPROACH, approach(), phases)
        await self._timed(Phase.DESCEND, self._track(h["x"], h["y"], z_grip, yaw, enc0), phases)
        closed = await self._timed(Phase.CLOSE,
                                   self.gripper.set_opening(0.0, timeout=s.phase_timeout), phases)
        if closed < s.slip_opening:
            res.reason = "closed_on_nothing"
            await self._timed(Phase.LIFT, self._lift(), phases)
        else:
            await self._timed(Phase.LIFT, self._lift(), phases)
            w = await self._timed(Phase.VERIFY, self.gripper.opening(), phases)
            if w < s.slip_opening:
                res.reason = "slipped_in_lift"
            else:
                slipped = await self._timed(Phase.THROW, self._throw(), phases)
                if slipped:
                    res.reason = "slipped_in_throw"
                else:
                    res.verdict, res.reason = "success", "held_to_chute"
        phases["cycle"] = self.clock.now() - cycle_t0
        phases["plan_wall"] = plan_wall
        return res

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

    async def _throw(self) -> bool:
        """Carry to the chute in one move, the opening sensor watched every
        ``watch_period`` s on the way and once more at the chute; True if it
        slipped. Released either way: the fingers are commanded open and the
        gantry leaves after ``release_dwell`` s while they go on opening."""
        cx, cy, cz = self.s.chute
        p = await self.gantry.pose()
        move = asyncio.ensure_future(self._move(self._clamp(Pose(cx, cy, max(cz, p.z), p.yaw))))
        lowest = math.inf
        try:
            while not move.done():
                lowest = min(lowest, await self.gripper.opening())
                if lowest < self.s.slip_opening:
                    break                   # slipped: the move just finishes
                await self.clock.sleep(self.s.watch_period)
            await move
        finally:
            if not move.done():             # an error above: do not leave it running
                move.cancel()
            elif not move.cancelled():
                move.exception()            # retrieved: the error above is the one raised
        lowest = min(lowest, await self.gripper.opening())
        self._opening = asyncio.ensure_future(
            self.gripper.set_opening(self.geometry.max_opening, timeout=self.s.phase_timeout))
        self._opening.add_done_callback(_log_release_error)
        await self.clock.sleep(self.s.release_dwell)
        return lowest < self.s.slip_opening
