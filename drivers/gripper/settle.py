"""When has a commanded gripper opening settled? Shared by the gripper drivers.

The fingers either reach the command (within ``tol`` m) or stop on an
object: the sensed opening then stays within ``eps`` m for ``window`` s.
Readings are (t [s], opening [m]) pairs fed as they arrive.
"""

from __future__ import annotations

from collections import deque


class Settle:
    def __init__(self, command: float, t0: float, tol: float = 1e-3, eps: float = 3e-4,
                 window: float = 0.08) -> None:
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
        first_t = self.readings[0][0]
        if t - self.t0 < self.window or t - first_t < self.window:
            return False
        vals = [v for _, v in self.readings]
        return max(vals) - min(vals) <= self.eps
