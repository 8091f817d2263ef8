"""A kinematic stand-in for the pybullet world, for emulators and tests.

Satisfies ``AxisBackend`` and ``CellBackend``: a ``GantryModel``, a belt
integrated at its speed, an e-stop flag, a chute counter, and a gripper
whose opening moves toward its command at ``gripper_speed`` m/s but is
blocked by an object of width ``object_width`` (m) when it closes on one
(``object_width = 0``: nothing between the fingers). ``run_realtime``
steps it in wall time until the event is set.
"""

from __future__ import annotations

import threading
import time

from drivers.sim.kinematics import GantryModel


class KinematicCell:
    def __init__(self, gripper_speed: float = 0.5, max_opening: float = 0.30) -> None:
        self.lock = threading.RLock()
        self.gantry = GantryModel()
        self.estop = False
        self.chute_count = 0
        self.object_width = 0.0
        self.gripper_speed = gripper_speed
        self.max_opening = max_opening
        self._belt_speed = 0.0
        self._belt_position = 0.0
        self._opening = 0.0
        self._opening_cmd = 0.0
        self.t = 0.0

    def set_belt_speed(self, speed: float) -> None:
        self._belt_speed = max(0.0, float(speed))

    @property
    def belt_speed(self) -> float:
        return self._belt_speed

    @property
    def belt_position(self) -> float:
        return self._belt_position

    def set_gripper_opening(self, opening: float) -> None:
        self._opening_cmd = min(max(0.0, float(opening)), self.max_opening)

    def gripper_opening(self) -> float:
        return self._opening

    def step(self, dt: float) -> None:
        self.t += dt
        self.gantry.step(dt)
        if self.estop:
            self._belt_speed = 0.0
        self._belt_position += self._belt_speed * dt
        lo = min(self.object_width, self._opening) if self.object_width > 0 else 0.0
        target = max(self._opening_cmd, lo)
        d = target - self._opening
        stepmax = self.gripper_speed * dt
        self._opening += max(-stepmax, min(stepmax, d))

    def run_realtime(self, stop: threading.Event, dt: float = 0.002) -> None:
        last = time.monotonic()
        while not stop.is_set():
            time.sleep(dt)
            now = time.monotonic()
            with self.lock:
                self.step(now - last)
            last = now
