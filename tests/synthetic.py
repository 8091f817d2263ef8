"""Synthetic oblique depth views of boxes on a belt (test and benchmark helper).

Gantry frame: x along the belt, y across, z up, belt surface z = 0 (metres).

    cam = oblique_camera()                    # Xtion-like, at the belt's side
    boxes = random_pile(np.random.default_rng(0), 20, Grid())
    depth = render_boxes(boxes, cam, noise_rng=np.random.default_rng(1))
    truth = true_heightmap(boxes, Grid())
    calib = cam.calibration()                 # the exact projective map

Depth is metres along the optical axis, float32, 0 = invalid; the noise model
is Xtion/Kinect-like: sigma = 1.4e-3 z'^2 m, then 1 mm quantisation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from drivers.camera.base import Intrinsics
from zenpickd.calibration import ProjectiveCalibration
from zenpickd.perception.grid import Grid

XTION = Intrinsics(width=640, height=480, fx=570.0, fy=570.0, cx=319.5, cy=239.5)


@dataclass(frozen=True)
class Box:
    """A box on the belt: centre (x, y), sizes lx, ly (before yaw), height h,
    yaw (rad, about z), bottom at z0. Metres."""

    x: float
    y: float
    lx: float
    ly: float
    h: float
    yaw: float = 0.0
    z0: float = 0.0


@dataclass(frozen=True)
class SyntheticCamera:
    """Pinhole camera: intrinsics, rotation R (columns = camera x, y, z axes in
    the gantry frame) and optical centre (3,) in gantry metres."""

    intrinsics: Intrinsics
    R: np.ndarray
    centre: np.ndarray

    @property
    def shape(self) -> tuple[int, int]:
        return (self.intrinsics.height, self.intrinsics.width)

    def K(self) -> np.ndarray:
        i = self.intrinsics
        return np.array([[i.fx, 0, i.cx], [0, i.fy, i.cy], [0, 0, 1.0]])

    def project(self, points) -> np.ndarray:
        """(N, 3) gantry -> (N, 3) rows (u px, v px, z' m)."""
        pc = (np.asarray(points, dtype=float) - self.centre) @ self.R
        i = self.intrinsics
        return np.column_stack(
            [i.fx * pc[:, 0] / pc[:, 2] + i.cx, i.fy * pc[:, 1] / pc[:, 2] + i.cy, pc[:, 2]]
        )

    def backproject(self, cam_points) -> np.ndarray:
        """(N, 3) rows (u, v, z') -> (N, 3) gantry."""
        c = np.asarray(cam_points, dtype=float)
        i = self.intrinsics
        pc = np.column_stack(
            [(c[:, 0] - i.cx) / i.fx * c[:, 2], (c[:, 1] - i.cy) / i.fy * c[:, 2], c[:, 2]]
        )
        return pc @ self.R.T + self.centre

    def rays(self) -> np.ndarray:
        """(H*W, 3) gantry ray directions per pixel, scaled so that depth z' = t."""
        i = self.intrinsics
        v, u = np.mgrid[0:i.height, 0:i.width]
        d = np.stack([(u - i.cx) / i.fx, (v - i.cy) / i.fy, np.ones_like(u, float)], axis=-1)
        return d.reshape(-1, 3) @ self.R.T

    def calibration(self) -> ProjectiveCalibration:
        """The exact map [x y z 1] ~ M [u v 1/z' 1] of this camera."""
        A = self.R @ np.linalg.inv(self.K())
        M = np.zeros((4, 4))
        M[:3, 0:2] = A[:, 0:2]
        M[:3, 3] = A[:, 2]
        M[:3, 2] = self.centre
        M[3, 2] = 1.0
        return ProjectiveCalibration(matrix=M, rms=0.0, max_residual=0.0)


def oblique_camera(
    *,
    tilt_deg: float = 40.0,
    height: float = 1.6,
    x: float = 0.75,
    y: float = -0.8,
    intrinsics: Intrinsics = XTION,
) -> SyntheticCamera:
    """A camera at the belt's side (y < 0), ``height`` m up, looking across the
    belt (+y) and down, its optical axis ``tilt_deg`` from vertical. The image's
    u axis runs along +x; rows grow toward the camera. The defaults see the
    whole 1.5 x 1.0 m working area, so boxes cast shadows toward +y."""
    t = np.radians(tilt_deg)
    xc = np.array([1.0, 0.0, 0.0])
    yc = np.array([0.0, -np.cos(t), -np.sin(t)])
    zc = np.array([0.0, np.sin(t), -np.cos(t)])
    return SyntheticCamera(intrinsics, np.column_stack([xc, yc, zc]), np.array([x, y, height]))


def _box_hits(box: Box, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter t of the first hit with ``box`` (inf where missed), (N,)."""
    c, s = np.cos(box.yaw), np.sin(box.yaw)
    o = origin - np.array([box.x, box.y, box.z0 + 0.5 * box.h])
    # into the box frame (rotate by -yaw)
    ol = np.array([c * o[0] + s * o[1], -s * o[0] + c * o[1], o[2]])
    dl = np.column_stack([c * d[:, 0] + s * d[:, 1], -s * d[:, 0] + c * d[:, 1], d[:, 2]])
    half = np.array([0.5 * box.lx, 0.5 * box.ly, 0.5 * box.h])
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dl
        t1 = (-half - ol) * inv
        t2 = (half - ol) * inv
    t1 = np.where(np.isnan(t1), -np.inf, t1)
    t2 = np.where(np.isnan(t2), np.inf, t2)
    tmin = np.minimum(t1, t2).max(axis=1)
    tmax = np.maximum(t1, t2).min(axis=1)
    hit = (tmax >= tmin) & (tmax > 0)
    return np.where(hit, np.maximum(tmin, 0.0), np.inf)


def cast(boxes, origin, d) -> np.ndarray:
    """First-hit ray parameter over boxes and the belt plane z = 0, (N,)."""
    origin = np.asarray(origin, dtype=float)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[:, 2] < 0, -origin[2] / d[:, 2], np.inf)
    for b in boxes:
        t = np.minimum(t, _box_hits(b, origin, d))
    return t


def render_boxes(
    boxes,
    camera: SyntheticCamera,
    noise_rng: np.random.Generator | None = None,
    *,
    sigma_coeff: float = 1.4e-3,
    quantum: float = 0.001,
    dropout: float = 0.0,
) -> np.ndarray:
    """Depth image (H, W) float32 in metres of ``boxes`` on the belt; 0 = no hit.

    With ``noise_rng``: Gaussian depth noise sigma = sigma_coeff * z'^2, then
    quantisation to ``quantum`` m, then a ``dropout`` fraction of pixels set to 0.
    """
    t = cast(boxes, camera.centre, camera.rays())
    return _depth_image(t, camera.shape, noise_rng, sigma_coeff, quantum, dropout)


def _depth_image(t, shape, noise_rng, sigma_coeff: float, quantum: float,
                 dropout: float = 0.0) -> np.ndarray:
    """Ray distances ``t`` (inf = no hit) -> depth image float32, with the
    noise, quantisation and dropout of ``render_boxes``."""
    depth = np.where(np.isfinite(t), t, 0.0).reshape(shape)
    if noise_rng is not None:
        valid = depth > 0
        depth = depth + noise_rng.normal(0.0, 1.0, depth.shape) * sigma_coeff * depth ** 2
        if quantum > 0:
            depth = np.round(depth / quantum) * quantum
        if dropout > 0:
            valid &= noise_rng.random(depth.shape) >= dropout
        depth = np.where(valid, depth, 0.0)
    return depth.astype(np.float32)


def observe_points(
    camera: SyntheticCamera,
    gantry_points,
    rng: np.random.Generator | None = None,
    *,
    jitter_px: float = 0.3,
    sigma_coeff: float = 1.4e-3,
    quantum: float = 0.001,
) -> np.ndarray:
    """Camera readings (N, 3) rows (u, v, z') of gantry points, with pixel jitter,
    depth noise sigma = sigma_coeff * z'^2 and depth quantisation (rng=None: exact)."""
    cam = camera.project(gantry_points)
    if rng is None:
        return cam
    cam = cam.copy()
    cam[:, :2] += rng.normal(0.0, jitter_px, (len(cam), 2))
    cam[:, 2] += rng.normal(0.0, 1.0, len(cam)) * sigma_coeff * cam[:, 2] ** 2
    if quantum > 0:
        cam[:, 2] = np.round(cam[:, 2] / quantum) * quantum
    return cam


def true_heightmap(boxes, grid: Grid) -> np.ndarray:
    """(ny, nx) true top height at every cell centre (m)."""
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    hm = np.zeros(grid.shape)
    for b in boxes:
        c, s = np.cos(b.yaw), np.sin(b.yaw)
        dx, dy = X - b.x, Y - b.y
        lx = c * dx + s * dy
        ly = -s * dx + c * dy
        inside = (np.abs(lx) <= 0.5 * b.lx) & (np.abs(ly) <= 0.5 * b.ly)
        hm = np.where(inside, np.maximum(hm, b.z0 + b.h), hm)
    return hm


def true_max_possible(boxes, grid: Grid, camera: SyntheticCamera,
                      max_height: float = 0.6, steps: int = 121) -> np.ndarray:
    """(ny, nx) exact highest z in [0, max_height] over each cell centre whose
    line of sight to the camera is blocked by a box (0 where nothing hides it)."""
    xs, ys = grid.centres()
    X, Y = np.meshgrid(xs, ys)
    out = np.zeros(grid.shape)
    for z in np.linspace(0.0, max_height, steps):
        p = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z)])
        d = p - camera.centre
        t = np.full(len(p), np.inf)
        for b in boxes:
            t = np.minimum(t, _box_hits(b, camera.centre, d))
        hidden = (t < 1.0 - 1e-6).reshape(grid.shape)
        out = np.where(hidden, z, out)
    return out


def random_pile(rng: np.random.Generator, n: int, grid: Grid, *, margin: float = 0.1,
                size=(0.04, 0.25), height=(0.02, 0.15)) -> list[Box]:
    """``n`` random yawed boxes inside ``grid`` less ``margin`` m (they may overlap)."""
    x_lo, x_hi, y_lo, y_hi = grid.extent
    out = []
    for _ in range(n):
        out.append(Box(
            x=float(rng.uniform(x_lo + margin, x_hi - margin)),
            y=float(rng.uniform(y_lo + margin, y_hi - margin)),
            lx=float(rng.uniform(*size)),
            ly=float(rng.uniform(*size)),
            h=float(rng.uniform(*height)),
            yaw=float(rng.uniform(0, np.pi)),
        ))
    return out


@dataclass(frozen=True)
class Sphere:
    """A sphere: centre (x, y, z) and radius r, metres."""

    x: float
    y: float
    z: float
    r: float

    def front_depth(self, camera: SyntheticCamera) -> float:
        """Depth z' (m) of the surface point nearest the camera on the ray
        through the centre."""
        c = np.array([self.x, self.y, self.z])
        zc = camera.project(c[None])[0, 2]
        return float(zc * (1.0 - self.r / np.linalg.norm(c - camera.centre)))


def _sphere_hits(s: Sphere, origin: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Ray parameter t of the first hit with sphere ``s`` (inf where missed), (N,)."""
    oc = origin - np.array([s.x, s.y, s.z])
    a = np.einsum("ij,ij->i", d, d)
    b = d @ oc
    disc = b * b - a * (oc @ oc - s.r * s.r)
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def render_scene(
    boxes,
    spheres,
    camera: SyntheticCamera,
    noise_rng: np.random.Generator | None = None,
    *,
    sigma_coeff: float = 1.4e-3,
    quantum: float = 0.001,
) -> np.ndarray:
    """Depth image (H, W) float32 (m) of ``boxes`` and ``spheres`` on the belt,
    0 = no hit; noise as in ``render_boxes`` (no dropout)."""
    d = camera.rays()
    t = cast(boxes, camera.centre, d)
    for s in spheres:
        t = np.minimum(t, _sphere_hits(s, camera.centre, d))
    return _depth_image(t, camera.shape, noise_rng, sigma_coeff, quantum)
