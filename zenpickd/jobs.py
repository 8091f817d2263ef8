"""The jobs that own motion: picking, homing, calibrating.

A job is the body of the one task that may move the cell (see
``zenpickd.states``). The picking job loops over ``Picker.pick`` and, at
each safe point between picks, applies what the operator asked for (pause,
stop, a belt-mode change), lets training run and records the attempt; when
stopped it halts the belt and parks the gantry. A safe stop cancels a job
at whatever phase it is in; the devices' latches refuse anything it would
still send.
"""

from __future__ import annotations

import asyncio
import contextvars
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from drivers.errors import DeviceFault
from drivers.gantry.base import Pose
from zenpickd.logs import get_logger
from zenpickd.picking import PickResult
from zenpickd.states import Job

log = get_logger("zenpickd.jobs")

#: The job a piece of code runs for ("job-start-3"), or None outside jobs: set
#: by the supervisor when a job begins and inherited by every task the job
#: spawns, so a device-side record can tell which job sent a command.
MOTION_OWNER: contextvars.ContextVar[str | None] = contextvars.ContextVar("motion_owner",
                                                                         default=None)


class PickingJob:
    """Picks until stopped (or ``cell.max_picks``), pausing at safe points.

    ``sup`` is the supervisor (devices, picker, belt, training, stats, store,
    state, mode); the job reads them at each safe point.
    """

    def __init__(self, sup) -> None:
        self.sup = sup
        self.stop_requested = False
        self.done_reason = ""
        self._wake = asyncio.Event()
        self._belt_mode: str | None = None

    def wake(self) -> None:
        """Re-check the state now (a pause, resume, stop or mode change)."""
        self._wake.set()

    async def run(self) -> str:
        sup = self.sup
        d, cfg = sup.devices, sup.cfg
        if not d.gantry.homed:
            log.info("homing_before_picking")
            await d.gantry.home(timeout=cfg.gantry.home_timeout)
        while not self.stop_requested:
            if not await self._safe_point():
                break
            await sup.training.maybe_train(sup.stats.total_attempts)
            res = await sup.picker.pick()
            await self._after_pick(res)
            mp = cfg.cell.max_picks
            if mp and sup.stats.picks >= mp:
                log.info("max_picks_reached", picks=sup.stats.picks)
                self.done_reason = "max_picks"
                break
        await self._end()
        return self.done_reason or "stopped"

    async def _safe_point(self) -> bool:
        """Between picks: apply a pause (wait for resume) and a mode change;
        False when the job must end."""
        sup = self.sup
        if sup.state.job is Job.PAUSING:
            sup.state.apply("safe_point")
            sup.picker.drop_prefetch()        # its frame would be old on resume
            await sup.belt.halt()
            self._belt_mode = None
            log.info("paused_at_safe_point")
        while sup.state.job is Job.PAUSED and not self.stop_requested:
            self._wake.clear()
            await self._wake.wait()
        if self.stop_requested or sup.state.job is not Job.PICKING:
            return False
        if self._belt_mode != sup.mode:
            sup.picker.belt_speed = await sup.belt.apply(sup.mode)
            self._belt_mode = sup.mode
        return True

    async def _after_pick(self, res: PickResult) -> None:
        sup = self.sup
        for fn in sup.observers:
            try:
                fn(sup, res)
            except Exception:
                log.exception("observer_failed")
        n_bad = sup.stats.frame(res.bad_frame, res.reason)
        if res.bad_frame:
            log.warning("bad_frame", reason=res.reason, in_a_row=n_bad)
            if n_bad >= sup.cfg.frames.fault_after:
                raise DeviceFault(sup.devices.camera.name,
                                  f"{n_bad} bad depth frames in a row: {res.reason}")
            # never advance the belt unseen: wait for a good frame
            await sup.devices.clock.sleep(sup.cfg.picking.empty_wait)
            return
        if not res.attempted:
            log.info("nothing_to_pick", reason=res.reason, mode=sup.mode)
            if sup.mode == "clean":
                await sup.belt.advance()
            else:
                await sup.devices.clock.sleep(sup.cfg.picking.empty_wait)
            return
        label = 1 if res.verdict == "success" else 0
        res.attempt_id = await sup.record(res, label)
        sup.stats.add(label)
        log.info("pick", attempt=res.attempt_id, verdict=res.verdict, reason=res.reason,
                 handle={k: round(v, 4) for k, v in (res.handle or {}).items()},
                 score=res.score, model_version=res.model_version,
                 phases_s={k: round(v, 3) for k, v in res.phases.items()},
                 success_last_25=sup.stats.rate(25))

    async def _end(self) -> None:
        """A stopped job: halt the belt, park the gantry above the chute side."""
        sup = self.sup
        sup.picker.drop_prefetch()
        await sup.picker.settle_release()
        await sup.belt.halt()
        await park(sup.devices.gantry, sup.cfg)


async def park(gantry, cfg) -> None:
    """Move to ``gantry.park`` (up to the safe height first, then across)."""
    px, py, pz = cfg.gantry.park
    here = await gantry.pose()
    up = max(here.z, min(cfg.gantry.safe_z, pz))
    if here.z < up - 1e-3:
        await gantry.move_to(Pose(here.x, here.y, up, here.yaw),
                             timeout=cfg.picking.phase_timeout)
    await gantry.move_to(Pose(px, py, pz, here.yaw), timeout=cfg.picking.phase_timeout)


async def home_job(sup) -> str:
    await sup.devices.gantry.home(timeout=sup.cfg.gantry.home_timeout)
    return "homed"


async def calibrate_job(sup, points: int):
    """Calibrate in the configured volume with the background taken parked;
    returns the fit (saved and in use)."""
    from zenpickd.calibrate import run_calibration
    from zenpickd.calibration import CalibrationError

    cfg, d = sup.cfg, sup.devices
    px, py, pz = cfg.gantry.park
    cal = await run_calibration(
        d.camera, d.gantry, d.gripper, d.plc, d.clock, n=points,
        out_path=None, park=Pose(px, py, pz, 0.0),
        radius=cfg.calibration.sphere_radius, timeout=cfg.picking.phase_timeout,
        fit_in=sup.in_executor, **cfg.calibration_volume())
    why = sup.grid_out_of_view(cal)
    if why:                  # refused before it replaces the calibration in use
        raise CalibrationError(f"calibration not saved: {why}")
    await sup.in_executor(cal.save, cfg.calibration_path)
    sup.calibration = cal
    await sup.build_planner()
    log.info("calibrated", rms_m=cal.rms, max_residual_m=cal.max_residual)
    return cal


def attempt_of(res: PickResult, label: int, schema: int, clock_now: float, mode: str):
    """The store's Attempt for a pick result (features, raw slices and their unknown
    flags of the chosen candidate)."""
    from zenpickd.learning.store import Attempt

    plan, i = res.plan, res.plan.choice.index
    h = res.handle
    slices = unknown = None
    if plan.slices is not None:
        slices = plan.slices[i]
        unk = getattr(plan.slices, "unknown", None)
        unknown = None if unk is None else np.asarray(unk(i), np.uint8)
    return Attempt(
        x=h["x"], y=h["y"], z=h["z"], angle=h["angle"], opening=h["opening"],
        extra_opening=h["extra"], features=np.asarray(plan.features[i], np.float32),
        schema_version=schema, label=label, slices=slices, unknown_slices=unknown,
        score=res.score, model_version=res.model_version, clock_time=clock_now,
        wall_time=time.time(), timings=res.phases,
        extra={"reason": res.reason, "encoder": res.encoder_at_capture, "mode": mode},
    )


Observer = Callable[[Any, PickResult], None]
