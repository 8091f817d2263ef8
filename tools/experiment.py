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
import sys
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
    returns the Supervisor.

    With a ``calibration`` file the run starts from a copy of it and never
    calibrates itself: autostart is off and picking is started once the daemon
    is up (a calibration the daemon cannot use ends the run, saying why on
    stderr, with no attempt). Without one (or a path that does not exist) the
    daemon autocalibrates as configured."""
    from zenpickd.control import RpcError
    from zenpickd.states import Machine
    from zenpickd.supervisor import Supervisor

    state.mkdir(parents=True, exist_ok=True)
    given = calibration is not None and calibration.exists()
    if given:
        shutil.copy(calibration, state / "calibration.json")
        ov = cfgmod.merge(ov, {"cell": {"autostart": False}})
    if warm_db is not None:
        shutil.copy(warm_db, state / "attempts.sqlite")
    cfg = cfgmod.load(config, ov)
    fh = open(log_file or state / "zenpickd.log", "a", buffering=1)  # noqa: SIM115
    logs.configure(cfg.log_level, json=True, stream=fh)
    sup = Supervisor(cfg)
    sup.trainer_stderr = fh
    sup.observers.extend(observers)

    async def start() -> None:             # what autostart does, minus the autocalibration
        while sup.state.machine is Machine.STARTING:
            await asyncio.sleep(0.05)
        if sup.state.machine is not Machine.READY:
            return                           # a fault in bring-up: exit_on_fault ends it
        try:
            await sup.rpc_start()
        except RpcError as err:
            print(f"experiment: the daemon did not start picking in {state}: {err.message}",
                  file=sys.stderr)
            sup.request_stop("start refused")

    async def main():
        task = asyncio.create_task(sup.run())
        while sup.devices is None or sup.devices.world is None:
            if task.done():
                break
            await asyncio.sleep(0.05)
        starter = asyncio.create_task(start()) if given and sup.devices is not None else None
        if sup.devices is not None and on_ready is not None:
            on_ready(sup)
        try:
            return await task
        finally:
            if starter is not None:
                starter.cancel()

    try:
        asyncio.run(main())
    finally:
        fh.close()
    return sup


class NoCalibration(RuntimeError):
    """The daemon made no calibration on the empty belt."""


def calibrate_empty(state: Path, seed: int, extra: dict, *, config: Path = SIM) -> dict:
    """Let the daemon calibrate itself on an empty belt: a run in ``state`` (wiped
    first) whose world has no objects (``sim.objects = 0``, laid over ``extra``),
    without autostart: once up it homes if need be, calibrates as ``zenpickctl
    calibrate`` does, and stops. Returns ``{"objects": n}``, the objects the
    calibration run's world held (0 unless ``extra`` changed the world's make-up);
    raises NoCalibration naming ``state`` and the daemon's answer if no
    ``calibration.json`` came of it."""
    from zenpickd.control import RpcError
    from zenpickd.states import Machine

    if state.exists():
        shutil.rmtree(state)
    ov = overrides(state, seed, cfgmod.merge(extra, {"sim": {"objects": 0},
                                                     "cell": {"autostart": False}}))
    seen: dict = {}
    tasks: list = []

    async def calibrate(sup) -> None:
        try:
            while sup.state.machine is Machine.STARTING:
                await asyncio.sleep(0.05)
            if sup.state.machine is Machine.READY:
                if not sup.devices.gantry.homed:
                    await sup.rpc_home()
                await sup.rpc_calibrate()
        except RpcError as err:
            seen["error"] = err.message
        finally:
            sup.request_stop("calibration run done")

    def ready(sup) -> None:
        seen["objects"] = len(sup.devices.world.object_ids())
        tasks.append(asyncio.get_running_loop().create_task(calibrate(sup)))

    sup = run(state, ov, [], on_ready=ready, config=config)
    if not (state / "calibration.json").is_file():
        why = seen.get("error") or sup.fault or "no calibration.json"
        raise NoCalibration(f"the daemon did not calibrate on the empty belt: {why} "
                            f"(see {state})")
    return {"objects": seen.get("objects")}


def calibration_for(out: Path, given: Path | None, seed: int, extra: dict, *,
                    config: Path = SIM) -> tuple[Path, dict]:
    """The calibration every run under ``out`` starts from, written fresh to
    ``out/calibration.json``: a copy of ``given`` (a file the caller named), else
    the one ``calibrate_empty`` makes in ``out/calibrate``. Nothing else is read:
    a calibration left in ``out`` by an earlier invocation is replaced. Returns
    (the path, {"source": ..., "objects": objects in the calibration world or
    None when given})."""
    out.mkdir(parents=True, exist_ok=True)
    calib = out / "calibration.json"
    calib.unlink(missing_ok=True)
    if given is not None:
        shutil.copy(given, calib)
        return calib, {"source": str(given), "objects": None}
    state = out / "calibrate"
    seen = calibrate_empty(state, seed, extra, config=config)
    shutil.copy(state / "calibration.json", calib)
    return calib, {"source": "empty belt", **seen}


def check_calibration_arg(ap, path: Path | None) -> None:
    """argparse error unless ``--calibration`` is absent or names a file."""
    if path is not None and not path.is_file():
        ap.error(f"--calibration {path}: no such file")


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
