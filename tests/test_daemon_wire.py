"""The daemon over the real wire drivers (config/sim-wire.toml): CANopen CiA 402
gantry whose four drives run in their own processes (on the loopback relay
bus, the world following their positions), Modbus TCP PLC and the gripper on
PLC registers, against emulators that move the pybullet world in wall time."""

from __future__ import annotations

import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

from drivers.sim.waste import ObjectMix
from drivers.sim.world import World
from zenpickd.calibration import ProjectiveCalibration

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(300)


def test_picks_over_canopen_and_modbus(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    w = World(objects=ObjectMix.load().model_copy(update={"count": 0}))
    # the sim camera's exact map: this test is about the wire, not calibration
    ProjectiveCalibration(matrix=w.true_projective_matrix(), rms=0.0,
                          max_residual=0.0).save(state / "calibration.json")
    w.close()
    r = subprocess.run(
        [sys.executable, "-m", "zenpickd", "--config", str(ROOT / "config" / "sim-wire.toml"),
         "--set", f"cell.state_dir='{state}'", "--set", f"cell.runtime_dir='{tmp_path / 'run'}'",
         "--set", 'learning.schedule="never"', "--set", "cell.exit_on_fault=true",
         # silence limits for a loaded 2-core CI box; detection speed itself is
         # tested against each emulator in tests/test_drv_*.py
         "--set", "gantry.options.lost_max=2.0", "--set", "gantry.options.drive_heartbeat=0.5",
         "--set", "gantry.options.deadman=2.0", "--set", "plc.options.timeout=1.0",
         "--set", "gripper.options.timeout=1.0",
         "--picks", "3"],
        capture_output=True, text=True, timeout=280, cwd=ROOT)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-2000:]
    con = sqlite3.connect(state / "attempts.sqlite")
    try:
        n = con.execute("SELECT COUNT(*) FROM attempts").fetchone()[0]
    finally:
        con.close()
    assert n == 3
    assert '"event": "pick"' in r.stdout and "Canopen" not in r.stderr[-200:]
