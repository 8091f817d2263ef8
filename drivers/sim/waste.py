"""Seeded generator of novel waste objects, and the object-mix file.

Plain numpy: the generator returns shape descriptions (``WasteSpec``); the
world turns them into pybullet bodies. Five kinds:

- ``stone``: random convex hull of few points on a squashed ellipsoid, heavy;
- ``brick``: concrete/brick chunk, a box whose corners are jittered and chipped;
- ``wood``: planks and sticks, long thin boxes;
- ``metal``: L and U profiles, compounds of thin boxes;
- ``sheet``: thin flat plates.

Units: metres, kilograms, kg/m^3.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator
from scipy.spatial import ConvexHull

KINDS = ("stone", "brick", "wood", "metal", "sheet")
DEFAULT_MIX_PATH = Path(__file__).resolve().parents[2] / "config" / "objects.toml"


class KindMix(BaseModel):
    """One kind in the mix: share, size range of the longest extent (m), material."""

    model_config = ConfigDict(extra="forbid")

    share: float = Field(ge=0.0)
    size: tuple[float, float]
    density: float = Field(gt=0.0, le=20000.0)
    friction: float = Field(gt=0.0, le=2.0)

    @model_validator(mode="after")
    def _size_range(self) -> KindMix:
        lo, hi = self.size
        if not 0.02 <= lo <= hi <= 0.6:
            raise ValueError(
                f"size must be [min, max] with 0.02 <= min <= max <= 0.6 m, got {self.size}")
        return self


class ObjectMix(BaseModel):
    """The object mix: how many objects, in how many piles, of which kinds."""

    model_config = ConfigDict(extra="forbid")

    count: int = Field(default=80, ge=0, le=1000)
    piles: int = Field(default=3, ge=1, le=20)
    kinds: dict[Literal["stone", "brick", "wood", "metal", "sheet"], KindMix]

    @model_validator(mode="after")
    def _some_share(self) -> ObjectMix:
        if self.count > 0 and sum(k.share for k in self.kinds.values()) <= 0:
            raise ValueError("kinds: the shares must not all be 0")
        return self

    @classmethod
    def load(cls, path: str | Path | None = None) -> ObjectMix:
        """Read a TOML object-mix file (default ``config/objects.toml``).

        Raises ValueError naming the file, the key and the value on a bad file.
        """
        path = Path(path) if path is not None else DEFAULT_MIX_PATH
        try:
            data = tomllib.loads(path.read_text())
        except (OSError, tomllib.TOMLDecodeError) as e:
            raise ValueError(f"object mix {path}: cannot read: {e}") from e
        return cls.from_dict(data, source=str(path))

    @classmethod
    def from_dict(cls, data: dict, source: str = "<dict>") -> ObjectMix:
        try:
            return cls.model_validate(data)
        except ValidationError as e:
            msgs = []
            for err in e.errors():
                key = ".".join(str(p) for p in err["loc"])
                msgs.append(f"key '{key}': {err['msg']} (got {err.get('input')!r})")
            raise ValueError(f"object mix {source}: " + "; ".join(msgs)) from None


@dataclass
class Part:
    """One collision part: ``box`` (half extents) or ``hull`` (vertices (N, 3)),
    placed at ``offset`` (3,) in the object frame."""

    geom: Literal["box", "hull"]
    half_extents: tuple[float, float, float] | None = None
    vertices: np.ndarray | None = None
    offset: tuple[float, float, float] = (0.0, 0.0, 0.0)


@dataclass
class WasteSpec:
    """A generated object: kind, parts, mass (kg), friction, extent (3,) (m)."""

    kind: str
    parts: list[Part]
    mass: float
    friction: float
    extent: tuple[float, float, float]
    meta: dict = field(default_factory=dict)


def _stone(rng: np.random.Generator, size: float) -> tuple[list[Part], float, tuple]:
    axes = size * 0.5 * np.array([1.0, rng.uniform(0.55, 0.9), rng.uniform(0.4, 0.7)])
    n = int(rng.integers(10, 16))
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pts = d * axes * rng.uniform(0.8, 1.0, size=(n, 1))
    hull = ConvexHull(pts)
    pts = pts[hull.vertices] - pts[hull.vertices].mean(axis=0)
    ext = tuple(float(v) for v in pts.max(0) - pts.min(0))
    return [Part("hull", vertices=pts)], float(ConvexHull(pts).volume), ext


def _brick(rng: np.random.Generator, size: float) -> tuple[list[Part], float, tuple]:
    h = 0.5 * size * np.array([1.0, rng.uniform(0.45, 0.8), rng.uniform(0.3, 0.6)])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * h
    corners += rng.uniform(-0.12, 0.12, size=corners.shape) * h
    chip = int(rng.integers(0, 8))  # one chipped corner: replace it by three points
    c = corners[chip]
    cut = [c - np.sign(c) * np.eye(3)[k] * h[k] * rng.uniform(0.3, 0.6) for k in range(3)]
    pts = np.vstack([np.delete(corners, chip, axis=0), cut])
    pts -= pts.mean(axis=0)
    ext = tuple(float(v) for v in pts.max(0) - pts.min(0))
    return [Part("hull", vertices=pts)], float(ConvexHull(pts).volume), ext


def _wood(rng: np.random.Generator, size: float) -> tuple[list[Part], float, tuple]:
    stick = rng.uniform() < 0.4
    w = size * (rng.uniform(0.06, 0.12) if stick else rng.uniform(0.15, 0.35))
    t = max(0.012, min(w, size * rng.uniform(0.04, 0.1)))
    he = (0.5 * size, 0.5 * max(w, 0.02), 0.5 * t)
    return [Part("box", half_extents=he)], 8 * he[0] * he[1] * he[2], tuple(2 * v for v in he)


def _metal(rng: np.random.Generator, size: float) -> tuple[list[Part], float, tuple]:
    """L or U profile of length ``size``, flanges 30-70 mm, wall 6-8 mm."""
    length = size
    a = rng.uniform(0.03, 0.07)  # flange width
    t = rng.uniform(0.006, 0.008)
    parts = []
    if rng.uniform() < 0.5:  # L: base plate in y, upright flange at y = -a/2
        parts.append(Part("box", (0.5 * length, 0.5 * a, 0.5 * t),
                          offset=(0.0, 0.0, -0.5 * a + 0.5 * t)))
        parts.append(Part("box", (0.5 * length, 0.5 * t, 0.5 * (a - t)),
                          offset=(0.0, -0.5 * a + 0.5 * t, 0.5 * t)))
        vol = length * t * (2 * a - t)
        shape = "L"
    else:  # U: web and two flanges
        parts.append(Part("box", (0.5 * length, 0.5 * a, 0.5 * t),
                          offset=(0.0, 0.0, -0.5 * a + 0.5 * t)))
        for s in (-1, 1):
            parts.append(Part("box", (0.5 * length, 0.5 * t, 0.5 * (a - t)),
                              offset=(0.0, s * (0.5 * a - 0.5 * t), 0.5 * t)))
        vol = length * t * (3 * a - 2 * t)
        shape = "U"
    return parts, vol, (length, a, a), {"profile": shape}


def _sheet(rng: np.random.Generator, size: float) -> tuple[list[Part], float, tuple]:
    he = (0.5 * size, 0.5 * size * rng.uniform(0.4, 1.0), 0.5 * rng.uniform(0.006, 0.01))
    return [Part("box", half_extents=he)], 8 * he[0] * he[1] * he[2], tuple(2 * v for v in he)


_MAKERS = {"stone": _stone, "brick": _brick, "wood": _wood, "metal": _metal, "sheet": _sheet}


def make_object(kind: str, rng: np.random.Generator, mix: KindMix) -> WasteSpec:
    """One novel object of ``kind`` with the size and material of ``mix``."""
    if kind not in _MAKERS:
        raise ValueError(f"unknown object kind {kind!r}, expected one of {KINDS}")
    size = float(rng.uniform(*mix.size))
    out = _MAKERS[kind](rng, size)
    parts, vol, ext = out[:3]
    meta = out[3] if len(out) > 3 else {}
    mass = float(mix.density * vol)
    return WasteSpec(kind, parts, mass, mix.friction, ext, meta)


def generate(mix: ObjectMix, rng: np.random.Generator, count: int | None = None) -> list[WasteSpec]:
    """``count`` (default ``mix.count``) objects drawn by share from ``mix``."""
    n = mix.count if count is None else count
    kinds = [k for k in KINDS if k in mix.kinds and mix.kinds[k].share > 0]
    if n == 0:
        return []
    p = np.array([mix.kinds[k].share for k in kinds], dtype=float)
    p /= p.sum()
    picks = rng.choice(len(kinds), size=n, p=p)
    return [make_object(kinds[i], rng, mix.kinds[kinds[i]]) for i in picks]


def random_orientation(rng: np.random.Generator, flat: bool) -> tuple[float, float, float, float]:
    """A quaternion (x, y, z, w): random yaw; ``flat`` keeps the object lying,
    otherwise random tilt up to 40 degrees."""
    yaw = rng.uniform(-math.pi, math.pi)
    tilt = 0.0 if flat else rng.uniform(0, math.radians(40))
    ax = rng.normal(size=2)
    ax /= np.linalg.norm(ax) + 1e-12
    # q = q_yaw * q_tilt (tilt about a horizontal axis)
    qt = np.array([ax[0] * math.sin(tilt / 2), ax[1] * math.sin(tilt / 2), 0.0, math.cos(tilt / 2)])
    qy = np.array([0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)])
    x1, y1, z1, w1 = qy
    x2, y2, z2, w2 = qt
    q = (
        w1 * x2 + x1 * w2 + y1 * z2 - z1 * y2,
        w1 * y2 - x1 * z2 + y1 * w2 + z1 * x2,
        w1 * z2 + x1 * y2 - y1 * x2 + z1 * w2,
        w1 * w2 - x1 * x2 - y1 * y2 - z1 * z2,
    )
    return tuple(float(v) for v in q)
