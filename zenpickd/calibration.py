"""Camera-to-gantry calibration: the projective map, tip detection, gripper scales.

The camera gives, per pixel, (u, v, z') = (column, row, depth along the optical
axis in metres). Under a pinhole model a gantry point P = R z' K^-1 [u v 1] + t,
so in homogeneous coordinates

    [x y z 1]^T  ~  M [u v 1/z' 1]^T,        M a 4 x 4 matrix,

i.e. (u, v, 1/z') -> (x, y, z) is a projective transformation (the paper's
calibration model). ``fit_projective`` fits a general M (15 degrees of freedom,
which also absorbs a linear depth scale error) from the gripper-tip positions
seen by the camera at a grid of gantry positions. No I/O here except
``ProjectiveCalibration.save`` / ``load``.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import ndimage, optimize

FORMAT = "zenpick-projective-calibration"
FORMAT_VERSION = 1


class CalibrationError(ValueError):
    """The calibration data cannot give a trustworthy map; the message says why."""


def _as_points(name: str, a, min_rows: int = 1) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 3:
        raise CalibrationError(f"{name} must have shape (N, 3), got {a.shape}")
    if a.shape[0] < min_rows:
        raise CalibrationError(f"{name}: need at least {min_rows} points, got {a.shape[0]}")
    if not np.all(np.isfinite(a)):
        bad = int(np.count_nonzero(~np.all(np.isfinite(a), axis=1)))
        raise CalibrationError(f"{name}: {bad} rows contain NaN or inf")
    return a


def _normaliser(p: np.ndarray) -> np.ndarray:
    """4 x 4 affine T with T [p 1] centred and of unit spread per axis (Hartley-style)."""
    mean = p.mean(axis=0)
    std = p.std(axis=0)
    std = np.where(std > 0, std, 1.0)
    T = np.eye(4)
    T[:3, :3] = np.diag(1.0 / std)
    T[:3, 3] = -mean / std
    return T


def _planarity(p: np.ndarray) -> np.ndarray:
    """Singular values of the centred, per-axis-standardised points, descending, over s[0]."""
    q = (p - p.mean(axis=0)) / np.where(p.std(axis=0) > 0, p.std(axis=0), 1.0)
    s = np.linalg.svd(q, compute_uv=False)
    return s / s[0] if s[0] > 0 else s


def _apply(M: np.ndarray, cam: np.ndarray) -> np.ndarray:
    """cam (N, 3) rows (u, v, z') -> (N, 3) gantry."""
    h = np.column_stack([cam[:, 0], cam[:, 1], 1.0 / cam[:, 2], np.ones(len(cam))]) @ M.T
    return h[:, :3] / h[:, 3:4]


@dataclass(frozen=True)
class ProjectiveCalibration:
    """The fitted map [x y z 1] ~ matrix @ [u v 1/z' 1].

    matrix: (4, 4); rms, max_residual: 3-D residuals of the fit points (m);
    image_size: (height, width) px of the depth frames it was fitted on (None
    in files written before it was stored): a frame of another size cannot
    be projected with it.
    """

    matrix: np.ndarray
    rms: float
    max_residual: float
    n_points: int = 0
    image_size: tuple[int, int] | None = None

    def __post_init__(self) -> None:
        m = np.array(self.matrix, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise CalibrationError(f"matrix must be a finite (4, 4) array, got shape {m.shape}")
        if abs(np.linalg.det(m)) < 1e-300:
            raise CalibrationError("matrix is singular: not a projective transformation")
        m.setflags(write=False)
        object.__setattr__(self, "matrix", m)
        if self.image_size is not None:
            hw = tuple(int(v) for v in self.image_size)
            if len(hw) != 2 or min(hw) < 1:
                raise CalibrationError(f"image_size must be (height, width) > 0 px, got "
                                       f"{self.image_size}")
            object.__setattr__(self, "image_size", hw)
        inv = np.linalg.inv(m)
        inv.setflags(write=False)
        object.__setattr__(self, "_inv", inv)

    @property
    def inverse_matrix(self) -> np.ndarray:
        """(4, 4): [u v 1/z' 1] ~ inverse_matrix @ [x y z 1]."""
        return self._inv  # type: ignore[attr-defined]

    def apply(self, camera_points) -> np.ndarray:
        """(N, 3) rows (u px, v px, z' m) -> (N, 3) gantry (x, y, z) m."""
        cam = np.asarray(camera_points, dtype=np.float64)
        if cam.ndim != 2 or cam.shape[1] != 3:
            raise ValueError(f"camera_points must be (N, 3), got {cam.shape}")
        return _apply(self.matrix, cam)

    def inverse(self, gantry_points) -> np.ndarray:
        """(N, 3) gantry (x, y, z) m -> (N, 3) rows (u px, v px, z' m).

        z' <= 0 (or inf) means the point is behind (or on the plane of) the camera.
        """
        g = np.asarray(gantry_points, dtype=np.float64)
        if g.ndim != 2 or g.shape[1] != 3:
            raise ValueError(f"gantry_points must be (N, 3), got {g.shape}")
        h = np.column_stack([g, np.ones(len(g))]) @ self._inv.T  # type: ignore[attr-defined]
        with np.errstate(divide="ignore", invalid="ignore"):
            return np.column_stack([h[:, 0] / h[:, 3], h[:, 1] / h[:, 3], h[:, 3] / h[:, 2]])

    def camera_centre(self) -> np.ndarray:
        """(3,) gantry position of the optical centre (m).

        Along a pixel's ray 1/z' -> inf at the centre, so [u v 1/z' 1] / (1/z')
        -> [0 0 1 0] for every pixel: the centre is M [0 0 1 0]^T, the third
        column of M, dehomogenised.
        """
        c = self.matrix[:, 2]
        if abs(c[3]) < 1e-12 * np.linalg.norm(c):
            raise CalibrationError("the fitted map puts the camera centre at infinity")
        return c[:3] / c[3]

    def to_dict(self) -> dict:
        return {
            "format": FORMAT,
            "version": FORMAT_VERSION,
            "matrix": [[float(v) for v in row] for row in self.matrix],
            "rms_m": float(self.rms),
            "max_residual_m": float(self.max_residual),
            "n_points": int(self.n_points),
            "image_size": None if self.image_size is None else list(self.image_size),
        }

    @classmethod
    def from_dict(cls, d: dict) -> ProjectiveCalibration:
        if not isinstance(d, dict) or d.get("format") != FORMAT:
            raise CalibrationError(f"not a {FORMAT} document (format={d.get('format')!r})"
                                   if isinstance(d, dict) else "calibration must be a JSON object")
        if d.get("version") != FORMAT_VERSION:
            raise CalibrationError(
                f"calibration format version {d.get('version')!r} is not supported "
                f"(this build reads version {FORMAT_VERSION})"
            )
        try:
            return cls(
                matrix=np.asarray(d["matrix"], dtype=np.float64),
                rms=float(d["rms_m"]),
                max_residual=float(d["max_residual_m"]),
                n_points=int(d.get("n_points", 0)),
                image_size=None if d.get("image_size") is None
                else tuple(int(v) for v in d["image_size"]),
            )
        except (KeyError, TypeError, ValueError) as e:
            if isinstance(e, CalibrationError):
                raise
            raise CalibrationError(f"malformed calibration document: {e!r}") from e

    def save(self, path: str | os.PathLike) -> None:
        """Write JSON atomically: temp file in the same directory, fsync, rename, fsync dir."""
        path = Path(path)
        data = json.dumps(self.to_dict(), indent=2).encode()
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(data)
                f.flush()
                os.fsync(f.fileno())
            os.replace(tmp, path)
        except BaseException:
            try:
                os.unlink(tmp)
            except FileNotFoundError:
                pass
            raise
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)

    @classmethod
    def load(cls, path: str | os.PathLike) -> ProjectiveCalibration:
        try:
            d = json.loads(Path(path).read_text())
        except json.JSONDecodeError as e:
            raise CalibrationError(f"{path}: not valid JSON ({e})") from e
        return cls.from_dict(d)


def fit_projective(
    camera_points,
    gantry_points,
    *,
    max_rms: float = 0.005,
    min_planarity: float = 0.02,
    max_condition: float = 1e7,
) -> ProjectiveCalibration:
    """Fit [x y z 1] ~ M [u v 1/z' 1] to corresponding points.

    camera_points: (N, 3) rows (u px, v px, z' m), z' > 0.
    gantry_points: (N, 3) rows (x, y, z) m.  N >= 8.
    Linear DLT on normalised coordinates, then Levenberg-Marquardt on the
    3-D residuals in metres. Raises CalibrationError when the points are too
    few, non-finite, (nearly) coplanar or collinear in either space (smallest
    relative singular value of the standardised points < ``min_planarity``),
    the linear system is ill-conditioned (> ``max_condition``), or the RMS
    residual exceeds ``max_rms`` metres.
    """
    cam = _as_points("camera_points", camera_points)
    gan = _as_points("gantry_points", gantry_points)
    if cam.shape[0] != gan.shape[0]:
        raise CalibrationError(
            f"camera_points has {cam.shape[0]} rows but gantry_points has {gan.shape[0]}"
        )
    n = cam.shape[0]
    if n < 8:
        raise CalibrationError(f"need at least 8 point pairs, got {n}")
    if np.any(cam[:, 2] <= 0):
        raise CalibrationError(
            f"camera depths z' must be > 0 m, got min {cam[:, 2].min():.4g} m"
        )
    for name, pts in (("gantry", gan), ("camera (u, v, 1/z')", None)):
        if pts is None:
            pts = np.column_stack([cam[:, :2], 1.0 / cam[:, 2]])
        s = _planarity(pts)
        if s[1] < min_planarity:
            raise CalibrationError(
                f"{name} points are (nearly) collinear (relative singular values "
                f"{np.round(s, 4).tolist()}): spread the grid in all three axes"
            )
        if s[2] < min_planarity:
            raise CalibrationError(
                f"{name} points are (nearly) coplanar (relative singular values "
                f"{np.round(s, 4).tolist()}, need > {min_planarity}): use several heights"
            )

    p = np.column_stack([cam[:, :2], 1.0 / cam[:, 2]])
    Tc, Tg = _normaliser(p), _normaliser(gan)
    pn = np.column_stack([p, np.ones(n)]) @ Tc.T          # (N, 4)
    gn = (np.column_stack([gan, np.ones(n)]) @ Tg.T)[:, :3]
    # x_k (m4 . p) - (m_k . p) = 0 for k = 0, 1, 2
    A = np.zeros((3 * n, 16))
    for k in range(3):
        A[k::3, 4 * k:4 * k + 4] = -pn
        A[k::3, 12:16] = gn[:, k:k + 1] * pn
    s = np.linalg.svd(A, compute_uv=False)
    cond = s[0] / max(s[-2], 1e-300)
    if cond > max_condition:
        raise CalibrationError(
            f"calibration system is ill-conditioned (condition number {cond:.3g} > "
            f"{max_condition:.3g}): the points do not pin down a projective map"
        )
    _, _, vt = np.linalg.svd(A)
    Mn = vt[-1].reshape(4, 4)
    Tg_inv = np.linalg.inv(Tg)

    def residuals(m: np.ndarray) -> np.ndarray:
        M = Tg_inv @ m.reshape(4, 4) @ Tc
        h = np.column_stack([p, np.ones(n)]) @ M.T
        return (h[:, :3] / h[:, 3:4] - gan).ravel()

    r0 = residuals(Mn.ravel())
    if not np.all(np.isfinite(r0)):
        raise CalibrationError("linear fit maps some points to infinity: data inconsistent")
    sol = optimize.least_squares(residuals, Mn.ravel(), method="lm", x_scale="jac")
    m = sol.x if np.all(np.isfinite(sol.fun)) and sol.cost <= 0.5 * r0 @ r0 else Mn.ravel()
    M = Tg_inv @ m.reshape(4, 4) @ Tc
    res = np.linalg.norm(residuals(m).reshape(n, 3), axis=1)
    rms = float(np.sqrt(np.mean(res ** 2)))
    if rms > max_rms:
        raise CalibrationError(
            f"RMS residual {rms * 1000:.2f} mm exceeds {max_rms * 1000:.2f} mm "
            f"(worst point {int(np.argmax(res))}: {res.max() * 1000:.2f} mm): "
            "check tip detections and the gantry positions"
        )
    return ProjectiveCalibration(
        matrix=M / np.linalg.norm(M), rms=rms, max_residual=float(res.max()), n_points=n
    )


def grid_positions(
    n: int = 60,
    x_range: tuple[float, float] = (0.15, 1.35),
    y_range: tuple[float, float] = (0.1, 0.9),
    z_range: tuple[float, float] = (0.05, 0.35),
) -> np.ndarray:
    """(n, 3) gantry calibration positions (m) on a regular 3-D grid.

    The grid shape (nx, ny, nz) is the factorisation of n with >= 3 per axis
    where possible and the aspect closest to that of the ranges (n=60 over the
    default 1.2 x 0.8 x 0.3 m gives 5 x 4 x 3). Ordered z-major, then y, then x
    in boustrophedon order so consecutive moves are short.
    """
    if n < 8:
        raise ValueError(f"n must be >= 8 calibration positions, got {n}")
    ext = np.array([x_range[1] - x_range[0], y_range[1] - y_range[0], z_range[1] - z_range[0]])
    if np.any(ext <= 0):
        raise ValueError(f"ranges must be increasing, got {x_range}, {y_range}, {z_range}")
    best = None
    for nz in range(2, n + 1):
        for ny in range(2, n // nz + 1):
            if n % (nz * ny) or n // (nz * ny) < 2:
                continue
            shape = np.array([n // (nz * ny), ny, nz], dtype=float)
            target = ext / ext.sum() * shape.sum()
            score = (
                int(shape.min() < 3),   # prefer >= 3 per axis (curvature in every axis)
                float(np.sum((np.log(shape) - np.log(np.maximum(target, 1))) ** 2)),
            )
            if best is None or score < best[0]:
                best = (score, tuple(int(v) for v in shape))
    if best is None:
        raise ValueError(f"n={n} has no factorisation into a 3-D grid with >= 2 per axis")
    nx, ny, nz = best[1]
    xs = np.linspace(*x_range, nx)
    ys = np.linspace(*y_range, ny)
    zs = np.linspace(*z_range, nz)
    out = []
    for k, z in enumerate(zs):
        for i, y in enumerate(ys):
            row = xs if (i + k * ny) % 2 == 0 else xs[::-1]
            out.extend((x, y, z) for x in row)
    return np.asarray(out)


def _fit_plane_inv_depth(background: np.ndarray, stride: int = 4) -> np.ndarray:
    """Least-squares plane 1/z' = a u + b v + c over valid background pixels: (3,)."""
    sub = background[::stride, ::stride]
    v, u = np.nonzero(np.isfinite(sub) & (sub > 0))
    if u.size < 3:
        raise CalibrationError("background image has fewer than 3 valid pixels")
    w = 1.0 / sub[v, u]
    A = np.column_stack([u * stride, v * stride, np.ones(u.size)]).astype(np.float64)
    coef, *_ = np.linalg.lstsq(A, w, rcond=None)
    # one pass of outlier rejection (objects left on the belt)
    r = A @ coef - w
    keep = np.abs(r) < 3.0 * max(np.std(r), 1e-9)
    if np.count_nonzero(keep) >= 3:
        coef, *_ = np.linalg.lstsq(A[keep], w[keep], rcond=None)
    return coef


def _foreground(depth, background, min_diff: float, noise_coeff: float,
                far_background: bool = False):
    """Foreground blobs of a depth image against the empty-belt background.

    Returns (depth (H, W), labels (H, W) int, blob sizes (n,), height proxy
    (H, W): metres above the belt plane along the ray, scaled by the median belt
    depth over the camera-to-belt distance; NaN off the foreground). With
    ``far_background``, pixels where the background is invalid (out of range)
    count as background at infinity. See ``detect_tip``.
    """
    d = np.asarray(depth, dtype=np.float64)
    b = np.asarray(background, dtype=np.float64)
    if d.ndim != 2 or d.shape != b.shape:
        raise CalibrationError(
            f"depth and background must be (H, W) of the same shape, got {d.shape}, {b.shape}"
        )
    dv = np.isfinite(d) & (d > 0)
    bv = np.isfinite(b) & (b > 0)
    # 3 x 3 medians tame per-pixel noise; an opening drops specks and thin
    # bridges that far-field noise would otherwise attach to the gripper's blob
    dm = ndimage.median_filter(np.where(dv, d, 0.0), size=3, mode="nearest")
    bm = ndimage.median_filter(np.where(bv, b, 0.0), size=3, mode="nearest")
    closer = dm < bm - min_diff - 3.0 * noise_coeff * bm * bm
    behind = ((bm <= 0) | closer) if far_background else (bv & closer)
    fg = dv & (dm > 0) & behind
    fg = ndimage.binary_opening(fg, structure=np.ones((3, 3), bool))
    labels, n = ndimage.label(fg)
    if n == 0:
        raise CalibrationError(
            f"no foreground: no pixel is closer than the background by > {min_diff} m "
            "plus 3 sigma of depth noise"
        )
    sizes = np.bincount(labels.ravel())[1:]
    a, bb, c = _fit_plane_inv_depth(np.where(bv, b, 0.0))
    vv, uu = np.nonzero(fg)
    # robust depth per pixel: median over its 3 x 3 neighbourhood (on the blob's
    # rim at most 3 of 9 neighbours are belt, so the median stays on the blob)
    zs = dm[vv, uu]
    z_plane = 1.0 / (a * uu + bb * vv + c)
    # perpendicular distance to the belt plane = dist * (1 - z'/z'_plane); the
    # plane's distance from the camera is unknown without intrinsics, so scale by
    # the median plane depth to get a band in roughly metres
    above = np.full(d.shape, np.nan)
    above[vv, uu] = (1.0 - zs / z_plane) * float(np.median(z_plane))
    return d, labels, sizes, above


def detect_tip(
    depth,
    background,
    *,
    min_diff: float = 0.02,
    min_pixels: int = 20,
    tip_band: float = 0.005,
    noise_coeff: float = 1.4e-3,
) -> tuple[float, float, float]:
    """Find the closed gripper's tip in a depth image: returns (u px, v px, z' m).

    depth, background: (H, W) metres along the optical axis, 0 or NaN = invalid;
    background shows the empty belt. Foreground = pixels closer than the
    background by more than ``min_diff`` + 3 sigma(z'), with the sensor's depth
    noise sigma = ``noise_coeff`` z'^2 (Xtion-like; 0 disables); the largest
    connected blob of at least ``min_pixels`` is the gripper. The belt plane is
    fitted in image space as 1/z' = a u + b v + c: under a pinhole model a 3-D plane n.P = d becomes
    1/z' = n.K^-1[u v 1]/d, linear in (u, v). A pixel's distance to the plane
    is then d |1 - z' / z'_plane(u, v)|, so "nearest the plane" needs no
    intrinsics. The tip is the centroid of the blob pixels within ``tip_band``
    (m, along the ray) of the nearest one, with their median depth.
    Raises CalibrationError when no blob is found.
    """
    d, labels, sizes, above_img = _foreground(depth, background, min_diff, noise_coeff)
    k = int(np.argmax(sizes)) + 1
    if sizes[k - 1] < min_pixels:
        raise CalibrationError(
            f"largest foreground blob has {int(sizes[k - 1])} pixels, need >= {min_pixels}"
        )
    vv, uu = np.nonzero(labels == k)
    z = d[vv, uu]
    above = above_img[vv, uu]
    near = above <= above.min() + tip_band
    u_tip = float(np.mean(uu[near]))
    v_tip = float(np.mean(vv[near]))
    return u_tip, v_tip, float(np.median(z[near]))


def _disc(radius: float) -> np.ndarray:
    """Boolean structuring element: the pixels within ``radius`` px of the centre."""
    n = int(np.floor(radius))
    y, x = np.mgrid[-n:n + 1, -n:n + 1]
    return x * x + y * y <= radius * radius + 1e-9


def _fit_rim(disc: np.ndarray, iterations: int = 3, tol: float = 1.0):
    """Circle through the rim pixels of a disc mask, robust to bumps: (u, v, rho) px.

    Algebraic (Kasa) least squares on the rim pixels' centres, then refits on
    those within ``tol`` px of the circle, so a finger part still attached to
    the disc (outside the circle) drops out. rho = fitted radius + 0.5 px (rim
    pixel centres lie half a pixel inside the silhouette).
    """
    rim = disc & ~ndimage.binary_erosion(disc)
    v, u = np.nonzero(rim)
    keep = np.ones(u.size, bool)
    for _ in range(iterations):
        A = np.column_stack([u[keep], v[keep], np.ones(np.count_nonzero(keep))]).astype(float)
        rhs = (u[keep] ** 2 + v[keep] ** 2).astype(float)
        (p, q, c), *_ = np.linalg.lstsq(A, rhs, rcond=None)
        uc, vc = 0.5 * p, 0.5 * q
        R = float(np.sqrt(max(c + uc * uc + vc * vc, 0.0)))
        keep = np.abs(np.hypot(u - uc, v - vc) - R) <= tol
        if np.count_nonzero(keep) < 6:
            raise CalibrationError("the sphere's rim is not round: fewer than 6 rim pixels fit")
    return float(uc), float(vc), R + 0.5


def detect_sphere(
    depth,
    background,
    *,
    radius: float = 0.025,
    band: float = 3.0,
    core: float = 0.6,
    min_diff: float = 0.02,
    min_pixels: int = 20,
    min_sphere_pixels: int = 12,
    noise_coeff: float = 1.4e-3,
) -> tuple[float, float, float]:
    """Find the calibration sphere hanging below the closed gripper.

    depth, background: (H, W) metres along the optical axis, 0 or NaN = invalid.
    radius: the sphere's radius (m). Returns (u px, v px, z' m): (u, v) the
    projection of the sphere's centre, z' the depth of its front surface on
    the ray through the centre (the centre itself lies ~``radius`` further
    along that ray; ``sphere_centre_depth`` converts once a map is known).

    The foreground blob is found as in ``detect_tip``. The sphere is the lowest
    part of the blob: its pixels within ``band`` radii (height proxy of
    ``detect_tip``) of the lowest one, holes filled, then opened with a disc of
    0.7 x the largest inscribed radius, which removes finger parts narrower
    than the sphere; the component holding the widest point is the sphere's
    disc. (u, v) = its centroid; the disc radius rho (px) follows from its area
    (pi rho^2). The depth is the median over the pixels within ``core`` x rho
    of the centroid, each corrected for the sphere's curvature (a pixel at
    lateral offset a = radius * dist / rho sees the surface
    radius - sqrt(radius^2 - a^2) further back). Raises CalibrationError when
    there is no blob, the disc is too small or it touches the image border
    (the sphere not fully in view).
    """
    if not (np.isfinite(radius) and radius > 0):
        raise CalibrationError(f"sphere radius must be > 0 m, got {radius}")
    d, labels, sizes, above = _foreground(depth, background, min_diff, noise_coeff,
                                          far_background=True)
    # the sphere hangs below the fingers, possibly as a blob of its own
    big = np.flatnonzero(sizes >= min_pixels) + 1
    if big.size == 0:
        raise CalibrationError(
            f"largest foreground blob has {int(sizes.max())} pixels, need >= {min_pixels}"
        )
    on = np.isin(labels, big)
    lowest = float(np.min(above[on]))
    cand = on & (above <= lowest + band * radius)
    if cand[0].any() or cand[-1].any() or cand[:, 0].any() or cand[:, -1].any():
        raise CalibrationError("the sphere touches the image border: not fully in view")
    cand = ndimage.binary_fill_holes(cand)
    edt = ndimage.distance_transform_edt(cand)
    inscribed = float(edt.max())
    if inscribed < 1.5:
        raise CalibrationError(
            f"lowest part of the blob is only {inscribed:.1f} px wide: no sphere of "
            f"radius {radius} m in view"
        )
    opened = ndimage.binary_opening(cand, structure=_disc(0.7 * inscribed))
    lab, n = ndimage.label(opened)
    peak = np.unravel_index(int(np.argmax(np.where(opened, edt, 0.0))), d.shape)
    if n == 0 or lab[peak] == 0:
        raise CalibrationError("the sphere's disc vanished in the opening: blob too irregular")
    disc = lab == lab[peak]
    sv, su = np.nonzero(disc)
    if sv.size < min_sphere_pixels:
        raise CalibrationError(
            f"sphere disc has {sv.size} pixels, need >= {min_sphere_pixels}"
        )
    uc, vc, rho = _fit_rim(disc)
    dist = np.hypot(su - uc, sv - vc)
    zc = d[sv, su]
    inner = (dist <= core * rho) & np.isfinite(zc) & (zc > 0)
    if np.count_nonzero(inner) < 3:
        raise CalibrationError("fewer than 3 valid depth pixels on the sphere's centre")
    a = np.minimum(radius * dist[inner] / rho, radius)
    z_front = zc[inner] - (radius - np.sqrt(radius * radius - a * a))
    return uc, vc, float(np.median(z_front))


@dataclass(frozen=True)
class GripperCalibration:
    """Linear maps between the gripper's raw opening signals and metres.

    opening (m, tip-to-tip) = opening_scale * raw + opening_offset;
    yaw_offset (rad) is added to a commanded yaw to get the axis position.
    """

    yaw_offset: float = 0.0
    opening_scale: float = 1.0
    opening_offset: float = 0.0

    def __post_init__(self) -> None:
        if not np.isfinite(self.opening_scale) or self.opening_scale == 0:
            raise CalibrationError(f"opening_scale must be finite and non-zero, got "
                                   f"{self.opening_scale}")

    def sensor_to_opening(self, raw):
        """Raw opening-sensor reading -> opening (m)."""
        out = self.opening_scale * np.asarray(raw, dtype=float) + self.opening_offset
        return float(out) if np.ndim(out) == 0 else out

    def opening_to_command(self, opening):
        """Desired opening (m) -> raw command in the sensor's units."""
        out = (np.asarray(opening, dtype=float) - self.opening_offset) / self.opening_scale
        return float(out) if np.ndim(out) == 0 else out

    def command_yaw(self, yaw: float) -> float:
        """Handle yaw (rad) -> yaw-axis command (rad)."""
        return float(yaw + self.yaw_offset)


def fit_gripper_opening(commanded, sensed, *, yaw_offset: float = 0.0) -> GripperCalibration:
    """Fit opening = scale * sensed + offset from known commanded openings (m).

    commanded: (N,) openings in metres set by known geometry (e.g. gauge blocks);
    sensed: (N,) raw sensor readings. Needs >= 2 distinct sensed values.
    """
    c = np.asarray(commanded, dtype=float).ravel()
    s = np.asarray(sensed, dtype=float).ravel()
    if c.shape != s.shape:
        raise CalibrationError(f"commanded has {c.size} values but sensed has {s.size}")
    if not (np.all(np.isfinite(c)) and np.all(np.isfinite(s))):
        raise CalibrationError("commanded and sensed must be finite")
    if np.unique(s).size < 2:
        raise CalibrationError(
            f"need >= 2 distinct sensed values to fit the opening, got {np.unique(s).size}"
        )
    scale, offset = np.polyfit(s, c, 1)
    return GripperCalibration(yaw_offset=yaw_offset, opening_scale=float(scale),
                              opening_offset=float(offset))


def share_in_view(calib: ProjectiveCalibration, extent: tuple[float, float, float, float],
                  image_size: tuple[int, int], n: int = 21) -> float:
    """Share of an ``n`` x ``n`` lattice of belt points (z = 0) over ``extent``
    (x_min, x_max, y_min, y_max, m) that the camera sees inside its image of
    ``image_size`` (height, width) px, in front of it."""
    x0, x1, y0, y1 = extent
    xs, ys = np.meshgrid(np.linspace(x0, x1, n), np.linspace(y0, y1, n))
    pts = np.stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)], axis=1)
    uvz = calib.inverse(pts)
    h, w = image_size
    ok = (np.isfinite(uvz).all(axis=1) & (uvz[:, 2] > 0) & (uvz[:, 0] >= 0) & (uvz[:, 0] < w)
          & (uvz[:, 1] >= 0) & (uvz[:, 1] < h))
    return float(ok.mean())
