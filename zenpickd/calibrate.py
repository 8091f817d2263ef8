"""The calibration procedure, end to end through the driver interfaces.

Clear the belt, take a background frame with the gripper out of the way,
move the calibration sphere (of known radius, on the closed fingers) over a
3-D grid of positions, detect it in each frame, fit the projective map
(u, v, 1/z') -> (x, y, z) from the sphere centres, refine the centres along
their rays and save the map atomically. Works on the real cell and on the
sim backends alike.
"""

from __future__ import annotations

import dataclasses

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
    detect_sphere,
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


def sphere_centres(calib: ProjectiveCalibration, surface: np.ndarray,
                   radius: float) -> np.ndarray:
    """Camera readings of the sphere's centre from those of its front surface.

    surface: (N, 3) rows (u px, v px, z' m) from ``detect_sphere``. Maps each
    surface point to gantry with ``calib``, moves it ``radius`` m further along
    the ray from the camera centre, and projects back: (N, 3) rows (u, v, z')
    (u, v unchanged: the centre lies on the same ray).
    """
    P = calib.apply(surface)
    ray = P - calib.camera_centre()
    C = P + radius * ray / np.linalg.norm(ray, axis=1, keepdims=True)
    return calib.inverse(C)


def fit_sphere_positions(surface, centres, radius: float, *, refine: int = 2,
                         max_rms: float = 0.005) -> ProjectiveCalibration:
    """Fit the map from sphere detections: surface (N, 3) camera readings of the
    front surface, centres (N, 3) gantry sphere centres (m).

    First fit with z'_centre ~ z'_surface + radius (exact on the optical axis),
    then ``refine`` times: place each centre ``radius`` behind its surface point
    along the ray through the current map's camera centre and refit. Only the
    last fit is held to ``max_rms``.
    """
    surface = np.asarray(surface, dtype=float)
    cam = surface + np.array([0.0, 0.0, radius])
    loose = max(max_rms, 0.05)
    calib = fit_projective(cam, centres, max_rms=loose if refine else max_rms)
    for i in range(refine):
        cam = sphere_centres(calib, surface, radius)
        calib = fit_projective(cam, centres, max_rms=max_rms if i == refine - 1 else loose)
    return calib


async def run_calibration(
    camera: Camera, gantry: Gantry, gripper: Gripper, plc: Plc, clock: Clock, *,
    n: int = 60, out_path=None, park: Pose | None = None,
    x_range=(0.15, 1.35), y_range=(0.1, 0.9), z_range=(0.05, 0.35),
    clear: bool = True, settle: float = 0.3, frames: int = 2, max_rms: float = 0.005,
    radius: float = 0.025, offset: float | None = None, refine: int = 2,
    min_clearance: float = 0.01, timeout: float = 10.0, fit_in=None,
) -> ProjectiveCalibration:
    """Calibrate camera to gantry with the calibration sphere; returns the fit
    and saves it to ``out_path``.

    The sphere (``radius`` m) hangs on the closed fingers, its centre
    ``offset`` m (default radius + 5 mm) below the closed tips. x/y/z_range:
    the grid of sphere-centre positions (m, gantry frame); the sphere's bottom
    must stay ``min_clearance`` m above the belt. A gripper with
    ``mount_calibration_sphere`` (the sim) gets the sphere mounted here and
    taken off at the end; on a real cell the operator clips it on first.
    park: where the gripper waits for the background frame, out of the
    camera's view (the daemon passes ``gantry.park``; default: the pose the
    gantry homes to). timeout: bound of each move (s). fit_in: an async
    ``f(fn, *args)`` running the fit off the event loop (None: inline). frames:
    detections averaged per position; refine: ray refinements of the sphere
    centres (see ``fit_sphere_positions``); max_rms: the largest accepted RMS
    fit residual (m). Raises CalibrationError when the sphere is found at too
    few positions or the fit is poor; ValueError for a bad grid.
    """
    offset = radius + 0.005 if offset is None else float(offset)
    if not radius > 0 or offset < radius:
        raise ValueError(f"sphere radius must be > 0 and offset >= radius, got radius {radius} "
                         f"m, offset {offset} m")
    if z_range[0] - radius < min_clearance:
        raise ValueError(
            f"lowest sphere centre z {z_range[0]} m leaves its bottom "
            f"{z_range[0] - radius:.3f} m above the belt, need >= {min_clearance} m"
        )
    targets = grid_positions(n, x_range, y_range, z_range)   # refuses a bad grid first

    async def off_loop(fn):
        return fn() if fit_in is None else await fit_in(fn)

    if not gantry.homed:
        await gantry.home()
    park = park or await gantry.pose()
    await gripper.set_opening(0.0)
    mount = getattr(gripper, "mount_calibration_sphere", None)
    if mount is not None:
        await mount(radius, offset)
    else:
        log.info("calibration sphere must be mounted on the closed fingers by the operator",
                 radius_m=radius, offset_m=offset)
    try:
        if clear:
            await clear_belt(camera, plc, clock)
        await gantry.move_to(park, timeout=timeout)
        await clock.sleep(settle)
        background = (await camera.capture()).depth
        surf, centres = [], []
        for i, (x, y, z) in enumerate(targets):
            await gantry.move_to(Pose(float(x), float(y), float(z + offset), 0.0),
                                 timeout=timeout)
            await clock.sleep(settle)
            await plc.heartbeat()
            seen = []
            for _ in range(frames):
                depth = (await camera.capture()).depth
                try:
                    seen.append(await off_loop(
                        lambda d=depth: detect_sphere(d, background, radius=radius)))
                except CalibrationError as e:
                    log.warning("sphere not found", x=float(x), y=float(y), z=float(z),
                                why=str(e))
            if seen:
                reached = await gantry.pose()
                surf.append(np.mean(seen, axis=0))
                centres.append((reached.x, reached.y, reached.z - offset))
            if (i + 1) % 10 == 0 or i + 1 == len(targets):
                log.info("calibration progress", visited=i + 1, of=len(targets),
                         found=len(surf))
        await gantry.move_to(park, timeout=timeout)
    finally:
        unmount = getattr(gripper, "unmount_calibration_sphere", None)
        if unmount is not None:
            await unmount()
    if len(surf) < max(8, n // 2):
        raise CalibrationError(f"sphere found at only {len(surf)} of {n} positions")
    args = (np.array(surf), np.array(centres), radius)
    calib = await off_loop(lambda: fit_sphere_positions(*args, refine=refine, max_rms=max_rms))
    calib = dataclasses.replace(calib, image_size=tuple(np.shape(background)))
    log.info("calibrated", positions=len(surf), rms_m=calib.rms, max_m=calib.max_residual)
    if out_path is not None:
        calib.save(out_path)
    return calib
