"""The experiment tools in --quick size: well-formed CSV, PNG and JSON from the
real daemon on the sim, and the clean-conveyor counts add up."""

from __future__ import annotations

import csv
import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(900)


def _run(*args: str) -> tuple[dict, str]:
    r = subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                       timeout=800)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    last = r.stdout.strip().splitlines()[-1]
    return json.loads(last), r.stdout


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    return tmp_path_factory.mktemp("exp")


def test_learning_curve_quick(out):
    res, _ = _run("tools/learning_curve.py", "--quick", "--out", str(out / "lc"))
    assert set(res["runs"]) == {"stage1", "every-100", "every-10s"}
    for name, run in res["runs"].items():
        assert run["fault"] is None, run
        assert run["attempts"] == 30
        assert all(0.0 <= b <= 1.0 for b in run["blocks"]) and len(run["blocks"]) == 3
        assert 0.0 <= run["label_noise"] <= 1.0
        rows = list(csv.DictReader((out / "lc" / f"{name}.csv").read_text().splitlines()))
        assert len(rows) == 30
        assert {"attempt", "score", "verdict_sensor", "verdict_truth",
                "model_version"} <= set(rows[0])
        assert all(r["verdict_sensor"] in ("0", "1") for r in rows)
    # the baseline never trains; the schedules that train get models once
    # both outcomes are in the store
    assert res["runs"]["stage1"]["models"] == 0
    png = out / "lc" / "learning_curve.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_clean_conveyor_quick_counts_add_up(out):
    cal = out / "lc" / "calibration.json"
    if cal.exists():  # reuse the learning-curve run's calibration
        shutil.copy(cal, out / "calibration.json")
    res, _ = _run("tools/clean_conveyor.py", "--quick", "--out", str(out / "cc"))
    assert res["fault"] is None, res
    assert res["in_chute"] + res["lost"] + res["left"] == res["objects"] == 6
    assert res["attempts"] >= 1
    rows = list(csv.DictReader((out / "cc" / "attempts.csv").read_text().splitlines()))
    assert len(rows) == res["attempts"]
    assert (out / "cc" / "snapshots.png").read_bytes()[:4] == b"\x89PNG"
