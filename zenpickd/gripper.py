"""The gripper as perception sees it: finger footprint in cells, arc, extra openings.

Conventions (shared with features and the sim): along a closing line, s is
a cell index and a finger "at s" is centred on cell s and covers
``thickness_cells`` cells along the line, ``width_cells`` across it. A handle's
contact cells s0 < s1 are the two finger centres; its opening is the gap
between the fingers' inner faces, (s1 - s0 - thickness_cells) * cell, which
is the tip-to-tip distance w of ``FingerGeometry`` (0 = fully closed).

Opening the gripper at a fixed pose swings the tips out on an arc and lifts
them by lift(w) = L - sqrt(L^2 - w^2/4).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from drivers.gripper.geometry import FingerGeometry


def _odd_cells(length: float, cell: float) -> int:
    """The odd number of cells nearest ``length`` (at least 1)."""
    n = length / cell
    return max(1, 2 * int(np.floor(n / 2.0)) + 1) if n >= 1 else 1


@dataclass(frozen=True)
class GripperModel:
    """geometry: the finger geometry (m); cell: heightmap cell (m);
    extra_openings: candidate extra openings e (m) applied before closing."""

    geometry: FingerGeometry = field(default_factory=FingerGeometry)
    cell: float = 0.005
    extra_openings: tuple[float, ...] = (0.0, 0.02, 0.04, 0.06, 0.08)

    def __post_init__(self) -> None:
        if not self.cell > 0:
            raise ValueError(f"cell must be > 0 m, got {self.cell}")
        e = tuple(float(v) for v in self.extra_openings)
        if not e or min(e) < 0 or list(e) != sorted(e):
            raise ValueError(f"extra_openings must be ascending and >= 0 m, got {e}")
        object.__setattr__(self, "extra_openings", e)

    @property
    def thickness_cells(self) -> int:
        """Finger extent along the closing direction, odd number of cells."""
        return _odd_cells(self.geometry.finger_thickness, self.cell)

    @property
    def width_cells(self) -> int:
        """Finger extent across the closing direction, odd number of cells."""
        return _odd_cells(self.geometry.finger_width, self.cell)

    @property
    def max_opening(self) -> float:
        return self.geometry.max_opening

    def lift(self, opening):
        """Tip rise (m) at ``opening`` (m) over the closed tips at the same pose."""
        return self.geometry.lift(opening)

    def opening_of_span(self, span_cells):
        """Opening (m, inner faces) of contact cells span_cells = s1 - s0 apart."""
        return np.maximum(np.asarray(span_cells) - self.thickness_cells, 0) * self.cell

    def span_of_opening(self, opening) -> np.ndarray:
        """s1 - s0 (cells) of a handle with ``opening`` (m)."""
        return np.rint(np.asarray(opening) / self.cell).astype(np.int64) + self.thickness_cells

    def max_span(self) -> int:
        """Largest s1 - s0 (cells) whose opening fits max_opening."""
        return int(np.floor(self.max_opening / self.cell + 1e-9)) + self.thickness_cells

    def allowed_extra_openings(self, profile, s0: int, s1: int, z: float, *,
                               tol: float = 0.0) -> np.ndarray:
        """Extra openings e (m) this handle can use, ascending.

        profile: (n,) max-filtered height curve h(s) along the closing line (m,
        one value per cell; the finger footprint is already in it); s0 < s1:
        contact cells; z: handle height (tip height closed on the handle, m).
        The gripper descends at opening o + e, the pose putting the tips at z
        when closed to o; opened, the tips sit at s0 - e/2, s1 + e/2 and at
        z + lift(o + e) - lift(o), and while closing they sweep down the arc
        to the contacts. e is allowed iff o + e <= max_opening and every cell
        the tips pass over stays below the tip path (+ ``tol``) and on the line.
        """
        h = np.asarray(profile, dtype=np.float64)
        o = float(self.opening_of_span(s1 - s0))
        lift_o = float(self.lift(o))
        out = []
        for e in self.extra_openings:
            if o + e > self.max_opening + 1e-9:
                break
            k = round(e / (2.0 * self.cell))
            if s0 - k < 0 or s1 + k >= h.size:
                continue
            steps = np.arange(k + 1)                      # cells out from the contact
            tip = z + np.asarray(self.lift(o + 2.0 * steps * self.cell)) - lift_o + tol
            if np.all(h[s0 - steps] <= tip) and np.all(h[s1 + steps] <= tip):
                out.append(e)
        return np.asarray(out)

    def allowed_extra_mask(self, profiles, s0, s1, z, *, tol: float = 0.0) -> np.ndarray:
        """Vectorised ``allowed_extra_openings``: (N, E) bool over extra_openings.

        profiles: (N, K) m; s0, s1: (N,) contact cells; z: (N,) handle heights (m).
        """
        h = np.asarray(profiles, dtype=np.float64)
        s0 = np.asarray(s0, dtype=np.int64)
        s1 = np.asarray(s1, dtype=np.int64)
        z = np.asarray(z, dtype=np.float64)
        n, K = h.shape
        o = self.opening_of_span(s1 - s0)
        lift_o = np.asarray(self.lift(o))
        rows = np.arange(n)[:, None]
        out = np.zeros((n, len(self.extra_openings)), bool)
        for q, e in enumerate(self.extra_openings):
            k = round(e / (2.0 * self.cell))
            ok = (o + e <= self.max_opening + 1e-9) & (s0 - k >= 0) & (s1 + k < K)
            steps = np.arange(k + 1)[None, :]
            tip = (z[:, None] + np.asarray(self.lift(o[:, None] + 2.0 * steps * self.cell))
                   - lift_o[:, None] + tol)
            left = np.clip(s0[:, None] - steps, 0, K - 1)
            right = np.clip(s1[:, None] + steps, 0, K - 1)
            ok &= np.all(h[rows, left] <= tip, axis=1) & np.all(h[rows, right] <= tip, axis=1)
            out[:, q] = ok
        return out
