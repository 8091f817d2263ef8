"""The handle: where and how the gripper grasps.

A set of handles is stored column-wise (struct of arrays), every array of
shape (N,):

x, y: gantry coordinates of the grasp centre (m); z: gripper height = the
finger-tip height when closed onto the handle (m above belt);
angle: closing direction from +x in [0, pi) (rad); opening: tip-to-tip
distance at contact (m); extra: extra opening applied before closing (m);
weight: stage-1 weight (sum of the two contact slopes, m).
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np


@dataclass
class Handles:
    x: np.ndarray
    y: np.ndarray
    z: np.ndarray
    angle: np.ndarray
    opening: np.ndarray
    extra: np.ndarray
    weight: np.ndarray

    def __post_init__(self) -> None:
        n = None
        for f in fields(self):
            a = np.asarray(getattr(self, f.name), dtype=np.float64).reshape(-1)
            setattr(self, f.name, a)
            if n is None:
                n = a.shape[0]
            elif a.shape[0] != n:
                raise ValueError(f"Handles.{f.name} has {a.shape[0]} rows, expected {n}")

    def __len__(self) -> int:
        return int(self.x.shape[0])

    def take(self, idx) -> Handles:
        """A subset (index array or boolean mask)."""
        return Handles(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})

    @classmethod
    def empty(cls) -> Handles:
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, z)

    @classmethod
    def concat(cls, parts: list[Handles]) -> Handles:
        if not parts:
            return cls.empty()
        return cls(
            **{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(cls)}
        )

    def row(self, i: int) -> dict[str, float]:
        """Handle ``i`` as a plain dict (for logs and the store)."""
        return {f.name: float(getattr(self, f.name)[i]) for f in fields(self)}
