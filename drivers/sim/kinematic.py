"""A kinematic cell without physics: the sim backends' world in milliseconds.

``KinematicWorld`` offers what ``SimGantry``, ``SimGripper``, ``SimPlc`` and
``SimCamera`` use of ``drivers.sim.world.World`` — a ``GantryModel``, a
belt with an encoder, a gripper whose fingers move at a finite speed and
stop on an object, an e-stop, a chute counter, a flat depth frame — and
records every motion command that reaches it (``commands``), with the
simulated time, the value and the asyncio task that sent it. Tests of the
daemon's states and stops use it where the pybullet world would be too
slow; it models no objects beyond "the fingers close on something of width
``object_width`` with probability ``p_hold``".
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass, field

import numpy as np

from drivers.camera.base import Intrinsics
from drivers.errors import DeviceFault
from drivers.gantry.base import MotionLimits, Pose
from drivers.gripper.geometry import FingerGeometry
from drivers.sim.config import default_travel
from drivers.sim.kinematics import GantryModel


@dataclass(frozen=True)
class _Gripper:
    geometry: FingerGeometry = field(default_factory=FingerGeometry)
    speed: float = 0.8


@dataclass(frozen=True)
class _Belt:
    max_speed: float = 0.5


@dataclass(frozen=True)
class KinematicConfig:
    physics_dt: float = 0.005
    limits: MotionLimits = field(default_factory=MotionLimits)
    travel: dict = field(default_factory=default_travel)
    park: Pose = field(default_factory=lambda: Pose(0.75, 1.3, 0.6, 0.0))
    gripper: _Gripper = field(default_factory=_Gripper)
    belt: _Belt = field(default_factory=_Belt)


@dataclass(frozen=True)
class Command:
    """One motion command as the device saw it: simulated time (s), kind
    ("gantry", "gripper", "belt"), value, and who sent it (``KinematicWorld.tagger``)."""

    t: float
    kind: str
    value: object
    task: str | None


def _task_name() -> str | None:
    try:
        task = asyncio.current_task()
    except RuntimeError:
        return None
    return None if task is None else task.get_name()


class _RecordingGantry(GantryModel):
    world: KinematicWorld | None = None

    def command(self, target, speed=1.0):
        w = self.world
        if w is not None:
            w._log("gantry", dict(target))
            if w.fail_next_move:
                w.fail_next_move = False
                self.halt()
                raise DeviceFault("gantry.x", "EMCY 0x8611 following error (injected)")
        return super().command(target, speed)

    def command_plan(self, plan):
        w = self.world
        if w is not None:
            end = plan.end
            w._log("gantry", dict(zip(("x", "y", "z", "yaw"), end.as_tuple(), strict=True)))
            if w.fail_next_move:
                w.fail_next_move = False
                self.halt()
                raise DeviceFault("gantry.x", "EMCY 0x8611 following error (injected)")
        return super().command_plan(plan)


class KinematicWorld:
    def __init__(self, config: KinematicConfig | None = None, seed: int = 0,
                 object_width: float = 0.05, p_hold: float = 0.5,
                 image: tuple[int, int] = (48, 64)) -> None:
        self.config = config or KinematicConfig()
        self.lock = threading.RLock()
        self.gantry = _RecordingGantry()
        self.gantry.world = self
        self.gantry.position.update(zip(("x", "y", "z", "yaw"), self.config.park.as_tuple(),
                                        strict=True))
        self.rng = np.random.default_rng(seed)
        self.object_width, self.p_hold = object_width, p_hold
        self.estop = False
        self.fail_next_move = False
        """The next gantry command ends in a drive fault (tests)."""
        self.chute_count = 0
        self.commands: list[Command] = []
        self.on_command: list = []
        """Callables ``f(Command)`` run as each command arrives (tests check invariants)."""
        self.tagger = _task_name
        """Names the sender of a command (default: the current asyncio task)."""
        self.plc_watchdog_s: float | None = None
        self.t = 0.0
        self._belt_speed = 0.0
        self._belt_position = 0.0
        self._opening = 0.0
        self._cmd = 0.0
        self._holding = 0.0            # width of what the fingers closed on (0: nothing)
        self._fed = 0.0
        h, w = image
        self.camera_intrinsics = Intrinsics(w, h, 0.9 * w, 0.9 * w, w / 2, h / 2)
        self._depth = np.full(image, 2.0, np.float32)

    def _log(self, kind: str, value) -> None:
        cmd = Command(self.t, kind, value, self.tagger())
        self.commands.append(cmd)
        for fn in list(self.on_command):
            fn(cmd)

    # -- belt and PLC ------------------------------------------------------------
    def set_belt_speed(self, v: float) -> None:
        v = float(v)
        if v > 0:
            self._log("belt", v)
        self._belt_speed = 0.0 if self.estop else max(0.0, v)

    @property
    def belt_speed(self) -> float:
        return self._belt_speed

    @property
    def belt_position(self) -> float:
        return self._belt_position

    def feed_plc_watchdog(self) -> None:
        self._fed = self.t

    # -- gripper -------------------------------------------------------------------
    def set_gripper_opening(self, target_m: float) -> None:
        self._log("gripper", float(target_m))
        self._cmd = float(target_m)
        if target_m > self._opening + 1e-4:
            if self._holding and self.gantry.position["z"] > 0.3:
                self.chute_count += 1           # released over the chute
            self._holding = 0.0
        elif self._opening > self.object_width and self.gantry.position["z"] < 0.2 \
                and self.rng.random() < self.p_hold:
            self._holding = self.object_width

    def gripper_opening(self) -> float:
        return self._opening

    @property
    def gripper_busy(self) -> bool:
        return abs(self._target() - self._opening) > 1e-4

    def _target(self) -> float:
        return max(self._cmd, self._holding)

    def mount_calibration_sphere(self, radius: float = 0.025, offset: float = 0.03) -> None:
        """Nothing to see in a flat frame: calibration finds no sphere here."""

    def unmount_calibration_sphere(self) -> None:
        pass

    # -- camera ----------------------------------------------------------------------
    def render_depth(self) -> tuple[np.ndarray, float]:
        return self._depth.copy(), self.t

    # -- time ----------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        with self.lock:
            h = self.config.physics_dt
            n = max(1, round(dt / h))
            for _ in range(n):
                self.t += h
                self.gantry.step(h)
                if self.estop:
                    self._belt_speed = 0.0
                wd = self.plc_watchdog_s
                if wd is not None and self.t - self._fed > wd:
                    self._belt_speed = 0.0
                self._belt_position += self._belt_speed * h
                d = self._target() - self._opening
                mx = self.config.gripper.speed * h
                self._opening += max(-mx, min(mx, d))

    def close(self) -> None:
        pass
