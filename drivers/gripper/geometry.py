"""Finger geometry of the two-finger gripper (a property of the device).

Each finger is a rigid link of length ``finger_length`` hinged on the
gripper's vertical axis; opening the gripper swings the tips apart on an
arc, so they also rise: with opening w (tip-to-tip distance, metres)

    w = 2 L sin(theta),      lift(w) = L (1 - cos(theta)) = L - sqrt(L^2 - w^2/4)

where ``lift`` is the height of the tips above where they are when the
gripper is closed at the same gripper pose. The picking side
(``zenpickd.gripper``) and the simulated gripper both use this model.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class FingerGeometry:
    """Gripper dimensions in metres.

    finger_length: hinge-to-tip length L.
    max_opening: widest tip-to-tip opening (< 2 L).
    finger_thickness: finger extent along the closing direction.
    finger_width: finger extent across the closing direction.
    """

    finger_length: float = 0.35
    max_opening: float = 0.30
    finger_thickness: float = 0.02
    finger_width: float = 0.06

    def __post_init__(self) -> None:
        if not 0 < self.max_opening < 2 * self.finger_length:
            raise ValueError(
                f"max_opening {self.max_opening} m must be in (0, 2*finger_length"
                f"={2 * self.finger_length} m)"
            )
        if self.finger_thickness <= 0 or self.finger_width <= 0:
            raise ValueError("finger_thickness and finger_width must be > 0 m")

    def lift(self, opening: float | np.ndarray) -> float | np.ndarray:
        """Tip height above the closed-tip height at ``opening`` (m)."""
        w = np.clip(np.asarray(opening, dtype=float), 0.0, self.max_opening)
        L = self.finger_length
        out = L - np.sqrt(L * L - 0.25 * w * w)
        return float(out) if np.ndim(out) == 0 else out

    def angle(self, opening: float | np.ndarray) -> float | np.ndarray:
        """Finger angle from vertical (rad) at ``opening`` (m)."""
        w = np.clip(np.asarray(opening, dtype=float), 0.0, self.max_opening)
        out = np.arcsin(0.5 * w / self.finger_length)
        return float(out) if np.ndim(out) == 0 else out
