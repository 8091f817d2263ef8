"""When has a commanded gripper opening settled? Shared by the gripper drivers.

The fingers either reach the command (last reading within ``tol`` m) or
stop on an object: over the last ``window`` s the mean of the older half of
the readings and the mean of the newer half differ by at most ``eps`` m
(means, so sensor noise of ~0.5 mm does not look like motion). Readings are
(t [s], opening [m]) pairs fed as they arrive; at least ``window`` s must
have passed since the command (``t0``).
"""

from __future__ import annotations

from collections import deque


class Settle:
    def __init__(self, command: float, t0: float, tol: float = 1e-3, eps: float = 1e-3,
                 window: float = 0.1) -> None:
        self.command, self.t0, self.tol, self.eps, self.window = command, t0, tol, eps, window
        self.readings: deque[tuple[float, float]] = deque()

    def add(self, t: float, opening: float) -> None:
        self.readings.append((t, opening))
        while len(self.readings) > 2 and self.readings[1][0] <= t - self.window:
            self.readings.popleft()

    @property
    def done(self) -> bool:
        if not self.readings:
            return False
        t, last = self.readings[-1]
        if abs(last - self.command) <= self.tol:
            return True
        if t - self.t0 < self.window or t - self.readings[0][0] < 0.9 * self.window:
            return False
        vals = [v for _, v in self.readings]
        if len(vals) < 4:
            return False
        h = len(vals) // 2
        return abs(sum(vals[:h]) / h - sum(vals[h:]) / (len(vals) - h)) <= self.eps
