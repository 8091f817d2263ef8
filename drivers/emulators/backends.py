"""What an emulator needs from the world behind it.

Emulators hold ``world.lock`` around every call. The world is stepped by
somebody else (``run_realtime`` in a thread when emulators run in wall
time). Units: metres, m/s, radians.
"""

from __future__ import annotations

import threading
from typing import Protocol, runtime_checkable

from drivers.sim.kinematics import GantryModel


@runtime_checkable
class AxisBackend(Protocol):
    """A gantry to move: ``gantry`` is a ``GantryModel`` (command, halt, position)."""

    lock: threading.RLock | threading.Lock
    gantry: GantryModel


@runtime_checkable
class GripperBackend(Protocol):
    lock: threading.RLock | threading.Lock

    def set_gripper_opening(self, opening: float) -> None: ...

    def gripper_opening(self) -> float: ...


@runtime_checkable
class CellBackend(GripperBackend, Protocol):
    """Belt, e-stop, chute counter and gripper, as the cell PLC sees them."""

    estop: bool
    chute_count: int

    def set_belt_speed(self, speed: float) -> None: ...

    @property
    def belt_position(self) -> float: ...
