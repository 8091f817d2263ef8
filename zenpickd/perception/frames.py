"""Is a depth frame fit to plan on? The check every frame passes first.

A frame the camera delivers can be unusable in ways the heightmap cannot
tell: another size than the calibration was fitted on (a camera that came
up in QVGA), readings beyond the camera's range (saturated or +inf pixels,
float32-max, 65535 mm) that would read as a flat, known belt, NaN, or too
few valid pixels to see anything. ``check_frame`` turns every reading
outside [min_range, max_range] or not finite into 0 (invalid: the
heightmap then treats those cells as unknown, at their maximum possible
height) and refuses the frame when its size is wrong or the valid share is
below ``min_valid``. Pure: arrays in, a verdict out.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: uint16 depth in mm (OpenNI2 DEPTH_1_MM); 65535 is a saturated reading.
U16_SATURATED = 65535


@dataclass(frozen=True)
class FrameLimits:
    """min_range, max_range: the camera's working range (m along the optical
    axis; an Xtion reads 0.8-3.5 m); min_valid: the least share of valid
    pixels a usable frame has; shape: (height, width) px the calibration was
    fitted on, or None when it does not say."""

    min_range: float = 0.4
    max_range: float = 4.0
    min_valid: float = 0.3
    shape: tuple[int, int] | None = None
    max_unknown: float = 0.5
    """The most of the working area (grid cells) a usable frame may leave unknown
    once projected: a frame valid elsewhere but blind over the belt (saturated,
    occluded) is refused too (``heightmap_check``)."""

    def __post_init__(self) -> None:
        if not 0.0 < self.min_range < self.max_range < 100.0:
            raise ValueError(f"frame range must be 0 < min < max < 100 m, got "
                             f"[{self.min_range}, {self.max_range}]")
        if not 0.0 < self.min_valid <= 1.0:
            raise ValueError(f"min_valid must be in (0, 1], got {self.min_valid}")


@dataclass(frozen=True)
class FrameCheck:
    """ok; reason (empty when ok); depth: (H, W) float32 m with invalid readings
    set to 0 (None when the frame cannot be used at all); valid: the share of
    valid pixels."""

    ok: bool
    reason: str
    depth: np.ndarray | None
    valid: float


def heightmap_check(unknown, limits: FrameLimits) -> str:
    """Why the projected frame is unusable ("" when it is fine): ``unknown`` (ny, nx)
    bool, the heightmap's unknown mask."""
    share = float(np.mean(unknown)) if np.size(unknown) else 1.0
    if share > limits.max_unknown:
        return (f"{100 * share:.0f} % of the working area is unknown in the depth frame "
                f"(at most {100 * limits.max_unknown:.0f} %)")
    return ""


def check_frame(depth, limits: FrameLimits) -> FrameCheck:
    """Check a depth frame (H, W): float metres or uint16 millimetres."""
    d = np.asarray(depth)
    if d.ndim != 2 or d.size == 0:
        return FrameCheck(False, f"depth frame has shape {d.shape}, expected (H, W)", None, 0.0)
    if limits.shape is not None and d.shape != tuple(limits.shape):
        return FrameCheck(False, f"depth frame is {d.shape[1]}x{d.shape[0]} px, the "
                                 f"calibration's is {limits.shape[1]}x{limits.shape[0]}",
                          None, 0.0)
    if d.dtype == np.uint16:
        m = d.astype(np.float32) * 1e-3
        m[d == U16_SATURATED] = 0.0
    elif np.issubdtype(d.dtype, np.floating) or np.issubdtype(d.dtype, np.integer):
        m = d.astype(np.float32, copy=True)
    else:
        return FrameCheck(False, f"depth frame dtype {d.dtype} is not a number", None, 0.0)
    with np.errstate(invalid="ignore"):
        good = np.isfinite(m) & (m >= limits.min_range) & (m <= limits.max_range)
    m[~good] = 0.0
    share = float(np.count_nonzero(good)) / good.size
    if share < limits.min_valid:
        return FrameCheck(False, f"only {100 * share:.1f} % of the depth frame is valid "
                                 f"(readings in [{limits.min_range:g}, {limits.max_range:g}] m)"
                                 f"; need {100 * limits.min_valid:.0f} %", m, share)
    return FrameCheck(True, "", m, share)
