"""Start-up refuses, with one clear line and exit code 2, what cannot work: an
unusable directory, an unknown backend, a grid the camera does not see."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from cellkit import kinematic_supervisor

ROOT = Path(__file__).resolve().parents[1]


def _run(tmp_path, *sets: str) -> subprocess.CompletedProcess:
    args = [sys.executable, "-m", "zenpickd", "--config", str(ROOT / "config" / "sim.toml"),
            "--set", f"cell.runtime_dir='{tmp_path / 'run'}'", "--set", "cell.autostart=false"]
    for s in sets:
        args += ["--set", s]
    return subprocess.run(args, capture_output=True, text=True, timeout=120, cwd=ROOT)


def test_a_state_dir_that_cannot_be_made_exits_2_in_one_line(tmp_path):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a directory")
    r = _run(tmp_path, f"cell.state_dir='{blocker / 'state'}'")
    assert r.returncode == 2
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("zenpickd:")]
    assert lines == [f"zenpickd: cannot start: cell.state_dir {blocker / 'state'}: "
                     "Not a directory"], r.stderr[-2000:]
    assert "Traceback" not in r.stderr + r.stdout


def test_an_unknown_backend_exits_2_naming_the_key(tmp_path):
    r = _run(tmp_path, f"cell.state_dir='{tmp_path / 's'}'", 'gantry.backend="ethercat"')
    assert r.returncode == 2
    assert "zenpickd: cannot start: gantry.backend = 'ethercat': unknown; choose one of " \
           "['canopen', 'serial', 'sim']" in r.stderr, r.stderr[-2000:]
    assert "Traceback" not in r.stderr + r.stdout


def test_a_grid_the_calibrated_camera_does_not_see_exits_2(tmp_path, capsys):
    from zenpickd.calibration import ProjectiveCalibration

    async def main():
        sup, _ = kinematic_supervisor(tmp_path)
        sup.cfg.cell.state_dir.mkdir(parents=True)
        shift = np.eye(4)
        shift[0, 3] = 10.0                         # the camera looks 10 m down the line
        ProjectiveCalibration(matrix=shift, rms=0.0, max_residual=0.0,
                              image_size=(48, 64)).save(sup.cfg.calibration_path)
        return await asyncio.wait_for(sup.run(), 60)

    assert asyncio.run(main()) == 2
    err = capsys.readouterr().err
    assert "zenpickd: cannot start: grid: only 0 % of the grid's belt area" in err


def _zenpickd(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "zenpickd", *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT)


@pytest.mark.parametrize("case", ["directory", "not-utf8"])
def test_an_unreadable_config_exits_2_in_one_line(tmp_path, case):
    path = tmp_path / "zenpickd.toml"
    if case == "directory":
        path.mkdir()
        want = "is a directory, not a config file"
    else:
        path.write_bytes(b'[cell]\nname = "\xff\xfe"\n')
        want = "not UTF-8 text"
    r = _zenpickd("--config", str(path))
    assert r.returncode == 2
    assert want in r.stderr and "Traceback" not in r.stderr, r.stderr[-1500:]


def test_a_missing_object_mix_exits_2_naming_the_key(tmp_path):
    r = _run(tmp_path, f"cell.state_dir='{tmp_path / 's'}'",
             f"sim.objects_file='{tmp_path / 'nonexistent.toml'}'")
    assert r.returncode == 2
    assert "zenpickd: cannot start: sim.objects_file: object mix" in r.stderr, r.stderr[-1500:]
    assert "Traceback" not in r.stderr + r.stdout


def test_a_corrupt_attempt_store_exits_2_naming_it(tmp_path):
    state = tmp_path / "s"
    state.mkdir()
    (state / "attempts.sqlite").write_bytes(b"this is not a database" * 100)
    r = _run(tmp_path, f"cell.state_dir='{state}'")
    assert r.returncode == 2
    assert f"zenpickd: cannot start: attempt store {state / 'attempts.sqlite'}" in r.stderr, \
        r.stderr[-1500:]
    assert "Traceback" not in r.stderr + r.stdout
