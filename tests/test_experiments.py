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


def test_scorer_credits_a_chute_arrival_to_the_pick_that_released_it():
    # the picker leaves the chute while the object still falls: the arrival
    # is seen during the next pick and must count for the one that threw it
    from types import SimpleNamespace

    sys.path.insert(0, str(ROOT / "tools"))
    import experiment as ex

    from drivers.sim.lockstep import SimClock
    from drivers.sim.waste import ObjectMix, Part, WasteSpec
    from drivers.sim.world import World

    w = World(seed=0, objects=ObjectMix(count=0, kinds={}))
    box = WasteSpec("brick", [Part("box", half_extents=(0.03, 0.05, 0.025))], 0.3, 0.7,
                    (0.06, 0.1, 0.05))
    w.add_object(box, (0.75, 0.5, 0.026))
    w.step(0.3)
    sup = SimpleNamespace(devices=SimpleNamespace(world=w, clock=SimClock(w)))

    def res(verdict):
        return SimpleNamespace(attempted=True, verdict=verdict, score=None, model_version=None,
                               phases={"cycle": 1.0}, reason="", plan=None)

    def go(**t):
        w.gantry.command(t)
        while w.gantry.moving:
            w.step(0.02)

    sc = ex.Scorer()
    sc.start(w)
    go(x=0.75, y=0.5, z=0.3, yaw=0.0)
    w.set_gripper_opening(0.12)
    w.step(0.3)
    go(z=0.01)
    w.set_gripper_opening(0.0)
    w.step(0.4)
    go(z=0.45)
    go(**dict(zip("xyz", w.config.chute.throw.as_tuple()[:3], strict=True)))
    w.set_gripper_opening(0.25)
    w.step(0.1)                           # released, still falling
    sc(sup, res("success"))
    assert [r.verdict_truth for r in sc.rows] == [0]
    w.step(1.0)                           # lands in the chute during the next pick
    sc(sup, res("failure"))
    assert [r.verdict_truth for r in sc.rows] == [1, 0]
    w.close()


def test_learning_curve_seeds_known_answer(tmp_path, capsys):
    sys.path.insert(0, str(ROOT / "tools"))
    import learning_curve_seeds as lcs

    # seed a: blocks of 4 at 25 %, 100 %; seed b: 50 %, 75 %
    for d, labels in (("a", [1, 0, 0, 0, 1, 1, 1, 1]), ("b", [1, 1, 0, 0, 1, 1, 1, 0])):
        (tmp_path / d).mkdir()
        with open(tmp_path / d / "every-10s.csv", "w") as f:
            f.write("attempt,score,verdict_sensor,verdict_truth,model_version,cycle_s,clock_s,"
                    "reason\n")
            for i, v in enumerate(labels):
                f.write(f"{i + 1},,{v},{v},,1.0,{i},x\n")
    assert lcs.main([str(tmp_path / "a"), str(tmp_path / "b"), "--block", "4",
                     "--png", str(tmp_path / "s.png")]) == 0
    res = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    r = res["every-10s"]
    assert r["mean"] == [0.375, 0.875] and r["min"] == [0.25, 0.75] and r["max"] == [0.5, 1.0]
    assert r["first_block_at_target"] == [8, None]
    assert (tmp_path / "s.png").stat().st_size > 1000
