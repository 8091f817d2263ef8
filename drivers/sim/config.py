"""Configuration of the simulated cell (``WorldConfig`` and its parts).

Gantry frame: x along belt travel, y across, z up, belt surface at z = 0.
Units: metres, radians, seconds, newtons.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from drivers.gantry.base import MotionLimits, Pose
from drivers.gripper.geometry import FingerGeometry


@dataclass(frozen=True)
class BeltConfig:
    """The belt: x from ``x_start`` (upstream end) to ``x_end`` (objects fall off
    downstream there), y from ``y_min`` to ``y_max``; working area x in
    [work_x0, work_x1] (the heightmap grid's default extent)."""

    x_start: float = -1.2
    x_end: float = 2.6
    y_min: float = 0.0
    y_max: float = 1.0
    work_x0: float = 0.0
    work_x1: float = 1.5
    friction: float = 0.8
    max_speed: float = 0.5


@dataclass(frozen=True)
class CameraConfig:
    """An Asus-Xtion-like depth camera mounted at the belt side, looking down
    obliquely at ``target``. Depth noise sigma = noise_k * z^2 (m), values
    quantised to ``quantum``; pixels outside [min_range, max_range], at
    grazing angles over ``grazing_deg`` or hit by random ``dropout`` read 0."""

    width: int = 640
    height: int = 480
    fov_v_deg: float = 45.0
    position: tuple[float, float, float] = (0.75, -0.65, 1.75)
    target: tuple[float, float, float] = (0.75, 0.5, 0.0)
    min_range: float = 0.5
    max_range: float = 3.5
    noise_k: float = 1.4e-3
    quantum: float = 1e-3
    dropout: float = 0.002
    grazing_deg: float = 82.0


@dataclass(frozen=True)
class ChuteConfig:
    """The chute mouth beside the belt (x, y ranges), and the throw pose above it."""

    x: tuple[float, float] = (0.35, 1.15)
    y: tuple[float, float] = (1.05, 1.6)
    throw: Pose = field(default_factory=lambda: Pose(0.75, 1.3, 0.45, 0.0))


@dataclass(frozen=True)
class GripperConfig:
    """Pneumatic-like gripper: finger speed (m/s of opening), grip force per
    finger (N), opening-sensor noise sigma (m)."""

    geometry: FingerGeometry = field(default_factory=FingerGeometry)
    force: float = 150.0
    speed: float = 0.8
    sensor_noise: float = 0.5e-3
    finger_mass: float = 0.3
    finger_friction: float = 0.05


def default_travel() -> dict[str, tuple[float, float]]:
    return {"x": (-0.2, 1.7), "y": (-0.1, 1.5), "z": (0.0, 0.8), "yaw": (-math.pi, math.pi)}


@dataclass(frozen=True)
class WorldConfig:
    """Everything that shapes the simulated cell.

    physics_dt: physics sub-step (s); solver_iterations: constraint solver
    iterations; return_delay: merry-go-round delay (s) before a thrown or
    fallen object comes back upstream; pile_region: ((x0, x1), (y0, y1)) where
    the initial pile is dropped; settle_s: simulated settling time after the drop;
    pile_on_belt: re-drop what the initial drop spilled off the belt or out of
    the working area until every object lies in it (counters then start at 0),
    for experiments that count the pile;
    freeze_distance: objects at rest this far (m) from the gripper tip are made
    static (0 = off), a measured speed lever;
    belt_frame: simulate in the belt's frame (objects resting on the running
    belt stand still in pybullet, so they sleep and freeze as on a standing
    belt); False: the belt is a heavy slab driven at the belt speed that
    carries objects by friction (every object stays awake while it runs).
    """

    belt: BeltConfig = field(default_factory=BeltConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    chute: ChuteConfig = field(default_factory=ChuteConfig)
    gripper: GripperConfig = field(default_factory=GripperConfig)
    limits: MotionLimits = field(default_factory=MotionLimits)
    travel: dict[str, tuple[float, float]] = field(default_factory=default_travel)
    park: Pose = field(default_factory=lambda: Pose(0.75, 1.3, 0.6, 0.0))
    return_delay: float = 20.0
    physics_dt: float = 1.0 / 240.0
    solver_iterations: int = 10
    sleeping: bool = True
    freeze_distance: float = 0.45
    belt_frame: bool = True
    pile_region: tuple[tuple[float, float], tuple[float, float]] = ((0.25, 1.25), (0.2, 0.8))
    settle_s: float = 1.5
    pile_on_belt: bool = False
    gui: bool = False

    def __post_init__(self) -> None:
        if not 1e-4 <= self.physics_dt <= 0.02:
            raise ValueError(f"physics_dt {self.physics_dt} s not in [1e-4, 0.02]")
        for ax in ("x", "y", "z", "yaw"):
            lo, hi = self.travel.get(ax, (None, None))
            if lo is None or not lo < hi:
                raise ValueError(f"travel[{ax!r}] must be (min, max) with min < max, got "
                                 f"{self.travel.get(ax)}")
