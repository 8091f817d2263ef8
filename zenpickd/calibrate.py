"""The calibration procedure, end to end through the driver interfaces.

Clear the belt, take a background frame with the gripper out of the way,
move the closed gripper over a 3-D grid of positions, detect the tip in each
frame, fit the projective map (u, v, 1/z') -> (x, y, z) and save it
atomically. Works on the real cell and on the sim backends alike.
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

from drivers.camera.base import Camera
from drivers.clock import Clock
from drivers.gantry.base import Gantry, Pose
from drivers.gripper.base import Gripper
from drivers.plc.base import Plc
from zenpickd.calibration import (
    CalibrationError,
    ProjectiveCalibration,
    detect_tip,
    fit_projective,
    grid_positions,
)
from zenpickd.logs import get_logger

log = get_logger("zenpickd.calibrate")


def _smooth(depth: np.ndarray) -> np.ndarray:
    return ndimage.median_filter(depth, size=3, mode="nearest")


async def clear_belt(camera: Camera, plc: Plc, clock: Clock, *, speed: float = 0.3,
                     max_time: float = 60.0, still: float = 0.01,
                     noise_k: float = 1.4e-3) -> None:
    """Run the belt until the view stops changing: two 3 x 3 median-filtered
    frames 1 s apart with the belt running differ in < 0.5 % of pixels by
    more than ``still`` m plus 6 sigma of depth noise (sigma = noise_k z^2),
    i.e. nothing on the belt moves past the camera. Raises CalibrationError
    after ``max_time`` s of belt running."""
    await plc.belt_run(speed)
    t0 = clock.now()
    try:
        prev = _smooth((await camera.capture()).depth)
        while True:
            await clock.sleep(1.0)
            await plc.heartbeat()
            cur = _smooth((await camera.capture()).depth)
            both = (prev > 0) & (cur > 0)
            diff = np.abs(cur - prev) > still + 6.0 * noise_k * cur * cur
            if np.count_nonzero(diff & both) < 0.005 * np.count_nonzero(both):
                return
            if clock.now() - t0 > max_time:
                raise CalibrationError(f"belt not clear after {max_time:.0f} s of running")
            prev = cur
    finally:
        await plc.belt_halt()


async def run_calibration(
    camera: Camera, gantry: Gantry, gripper: Gripper, plc: Plc, clock: Clock, *,
    n: int = 60, out_path=None, park: Pose | None = None,
    x_range=(0.15, 1.35), y_range=(0.1, 0.9), z_range=(0.05, 0.35),
    clear: bool = True, settle: float = 0.3, frames: int = 2, max_rms: float = 0.005,
) -> ProjectiveCalibration:
    """Calibrate camera to gantry; returns the fit and saves it to ``out_path``.

    park: where the gripper waits for the background frame (default: the
    pose the gantry homes to, which must be outside the working area).
    frames: tip detections averaged per position; max_rms: the largest
    accepted RMS fit residual (m). Raises CalibrationError
    when too few tips are found or the fit is poor.
    """
    if not gantry.homed:
        await gantry.home()
    park = park or await gantry.pose()
    await gripper.set_opening(0.0)
    if clear:
        await clear_belt(camera, plc, clock)
    await gantry.move_to(park)
    await clock.sleep(settle)
    background = (await camera.capture()).depth
    targets = grid_positions(n, x_range, y_range, z_range)
    cam_pts, gan_pts = [], []
    for x, y, z in targets:
        await gantry.move_to(Pose(float(x), float(y), float(z), 0.0))
        await clock.sleep(settle)
        await plc.heartbeat()
        seen = []
        for _ in range(frames):
            try:
                seen.append(detect_tip((await camera.capture()).depth, background))
            except CalibrationError as e:
                log.warning("tip not found", x=float(x), y=float(y), z=float(z), why=str(e))
        if seen:
            reached = await gantry.pose()
            cam_pts.append(np.mean(seen, axis=0))
            gan_pts.append((reached.x, reached.y, reached.z))
    await gantry.move_to(park)
    if len(cam_pts) < max(8, n // 2):
        raise CalibrationError(f"tip found at only {len(cam_pts)} of {n} positions")
    calib = fit_projective(np.array(cam_pts), np.array(gan_pts), max_rms=max_rms)
    log.info("calibrated", positions=len(cam_pts), rms_m=calib.rms, max_m=calib.max_residual)
    if out_path is not None:
        calib.save(out_path)
    return calib
