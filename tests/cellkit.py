"""A whole daemon on the kinematic cell, for tests of states and stops.

``kinematic_supervisor(tmp)`` builds the real ``Supervisor`` with the sim
backends on a ``KinematicWorld`` (no physics: milliseconds per pick) and a
planner that picks a fixed-size handle at a seeded random spot of the belt:
the states, jobs, latches and stops are under test, not the perception.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from drivers.camera.sim import SimCamera
from drivers.gantry.sim import SimGantry
from drivers.gripper.sim import SimGripper
from drivers.plc.sim import SimPlc
from drivers.sim.kinematic import KinematicWorld
from drivers.sim.lockstep import SimClock
from zenpickd import config as cfgmod
from zenpickd.perception.policy import Choice
from zenpickd.supervisor import Supervisor
from zenpickd.wiring import Devices, limits_of, travel_of


@dataclass
class _Plan:
    choice: Choice
    chosen: dict | None
    features: np.ndarray
    slices: object = None
    timings: dict = field(default_factory=dict)


class RandomSpotPlanner:
    """``plan(depth, model, rng)``: a handle of opening 0.08 m at a random spot of
    x in [0.3, 1.1], y in [0.2, 0.8] (m), 4 features."""

    def __init__(self, sup) -> None:
        self.sup = sup

    def plan(self, depth, model, rng):
        h = {"x": float(rng.uniform(0.3, 1.1)), "y": float(rng.uniform(0.2, 0.8)), "z": 0.03,
             "angle": float(rng.uniform(0, math.pi)), "opening": 0.08, "extra": 0.02,
             "weight": 0.05}
        return _Plan(Choice(index=0, score=None, reason="test"), h,
                     np.ones((1, 4), np.float32))


def kinematic_config(tmp, **sections) -> cfgmod.Config:
    data = {
        "cell": {"state_dir": str(tmp / "state"), "runtime_dir": str(tmp / "run"),
                 "autostart": False},
        "gantry": {"home_on_start": True},
        "learning": {"schedule": "never"},
        "picking": {"empty_wait": 0.2, "phase_timeout": 5.0},
    }
    for k, v in sections.items():
        data[k] = {**data.get(k, {}), **v}
    return cfgmod.parse(data)


def kinematic_supervisor(tmp, seed: int = 0, p_hold: float = 0.5, **sections):
    """(Supervisor, KinematicWorld) ready for ``await sup.run()``."""
    cfg = kinematic_config(tmp, **sections)
    world = KinematicWorld(seed=seed, p_hold=p_hold)
    devices = Devices(camera=SimCamera(world),
                      gantry=SimGantry(world, limits_of(cfg), travel_of(cfg)),
                      gripper=SimGripper(world), plc=SimPlc(world, watchdog_s=None),
                      clock=SimClock(world), world=world)
    sup = Supervisor(cfg, devices=devices, make_planner=RandomSpotPlanner)
    return sup, world
