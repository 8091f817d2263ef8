"""Shared harness of the paper's experiments: the real daemon (Supervisor,
picking state machine, trainer subprocess, hot-swap) on the sim world, with
an observer that scores each attempt against the world's ground truth.

Ground truth is read only here, for scoring; the daemon never sees it.
"""

from __future__ import annotations

import asyncio
import csv
import json
import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from zenpickd import config as cfgmod
from zenpickd import logs

ROOT = Path(__file__).resolve().parents[1]
SIM = ROOT / "config" / "sim.toml"

SCHEDULES = {
    "stage1": {"learning": {"schedule": "never"}},
    "every-100": {"learning": {"schedule": "every-n", "every_n": 100, "lockstep": True}},
    "every-10s": {"learning": {"schedule": "interval", "interval": 10.0, "lockstep": True}},
}


@dataclass
class Row:
    attempt: int
    score: float | None
    verdict_sensor: int
    verdict_truth: int
    model_version: int | None
    cycle_s: float
    clock_s: float
    reason: str


@dataclass
class Scorer:
    """Pick observer: labels each attempt by ground truth beside the opening
    sensor's verdict. An attempt is a true success when an object the gripper
    let go during it reaches the chute -- also after the pick has ended (the
    fingers release at the chute and the gantry leaves while the object
    falls), so arrivals are credited to the pick that released them."""

    rows: list[Row] = field(default_factory=list)
    keep_heightmaps: bool = False
    heightmaps: list = field(default_factory=list)
    """(attempts so far, heightmap float16) of every plan, when kept."""
    _counts: dict = field(default_factory=dict)
    _released_by: dict = field(default_factory=dict)
    _t_seen: float = -1.0

    def __call__(self, sup, res) -> None:
        world = sup.devices.world
        if self.keep_heightmaps and res.plan is not None:
            self.heightmaps.append((len(self.rows), res.plan.heightmap.astype(np.float16)))
        if res.attempted:
            self.rows.append(Row(
                attempt=len(self.rows) + 1, score=res.score,
                verdict_sensor=int(res.verdict == "success"), verdict_truth=0,
                model_version=res.model_version, cycle_s=res.phases.get("cycle", float("nan")),
                clock_s=sup.devices.clock.now(), reason=res.reason))
        self.credit(world, self.rows[-1] if res.attempted else None)

    def credit(self, world, row: Row | None) -> None:
        """Tie releases since the last call to ``row``; credit chute arrivals
        to the rows that released those objects."""
        for t, body in list(world.releases):
            if t > self._t_seen:
                self._t_seen = t
                if row is not None:
                    self._released_by[body] = row
        for body, g in world.ground_truth().items():
            n = g["in_chute"]
            if n > self._counts.get(body, 0) and body in self._released_by:
                self._released_by.pop(body).verdict_truth = 1
            self._counts[body] = n

    def start(self, world) -> None:
        self._counts = {b: g["in_chute"] for b, g in world.ground_truth().items()}
        self._t_seen = world.releases[-1][0] if world.releases else -1.0


def overrides(state: Path, seed: int, extra: dict) -> dict:
    base = {"cell": {"state_dir": str(state), "runtime_dir": str(state / "run"),
                     "autostart": True, "exit_when_done": True,
                     "exit_on_fault": True},
            "sim": {"seed": seed}, "picking": {"seed": seed}}
    return cfgmod.merge(base, extra)


def run(state: Path, ov: dict, observers, *, on_ready=None, calibration: Path | None = None,
        warm_db: Path | None = None, log_file: Path | None = None, config: Path = SIM):
    """Run the daemon (``config``, default the sim's) until it exits by itself;
    returns the Supervisor."""
    from zenpickd.supervisor import Supervisor

    state.mkdir(parents=True, exist_ok=True)
    if calibration is not None and calibration.exists():
        shutil.copy(calibration, state / "calibration.json")
    if warm_db is not None:
        shutil.copy(warm_db, state / "attempts.sqlite")
    cfg = cfgmod.load(config, ov)
    fh = open(log_file or state / "zenpickd.log", "a", buffering=1)  # noqa: SIM115
    logs.configure(cfg.log_level, json=True, stream=fh)
    sup = Supervisor(cfg)
    sup.trainer_stderr = fh
    sup.observers.extend(observers)

    async def main():
        task = asyncio.create_task(sup.run())
        while sup.devices is None or sup.devices.world is None:
            if task.done():
                break
            await asyncio.sleep(0.05)
        if sup.devices is not None and on_ready is not None:
            on_ready(sup)
        return await task

    try:
        asyncio.run(main())
    finally:
        fh.close()
    return sup


def write_csv(rows: list[Row], path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["attempt", "score", "verdict_sensor", "verdict_truth", "model_version",
                    "cycle_s", "clock_s", "reason"])
        for r in rows:
            w.writerow([r.attempt, "" if r.score is None else f"{r.score:.4f}",
                        r.verdict_sensor, r.verdict_truth,
                        "" if r.model_version is None else r.model_version,
                        f"{r.cycle_s:.3f}", f"{r.clock_s:.2f}", r.reason])


def label_noise(rows: list[Row]) -> float:
    if not rows:
        return float("nan")
    return float(np.mean([r.verdict_sensor != r.verdict_truth for r in rows]))


def dump(obj) -> str:
    return json.dumps(obj, default=lambda v: None if v != v else v)
