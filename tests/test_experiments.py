"""The experiment tools in --quick size: well-formed CSV, PNG and JSON from the
real daemon on the sim, the clean-conveyor counts add up; the tools calibrate on
an empty belt or start from the file named, and refuse runs that are not
results; the object-mix files differ from the default and land on the belt."""

from __future__ import annotations

import csv
import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.timeout(900)


def _run(*args: str) -> tuple[dict, str]:
    r = _call(*args)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-2000:]
    last = r.stdout.strip().splitlines()[-1]
    return json.loads(last), r.stdout


def _call(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=ROOT,
                          timeout=800)


def _no_json(stdout: str) -> bool:
    """True if no line of ``stdout`` is a JSON object (no result was presented)."""
    for line in stdout.splitlines():
        try:
            if isinstance(json.loads(line), dict):
                return False
        except ValueError:
            pass
    return True


@pytest.fixture(scope="module")
def out(tmp_path_factory):
    return tmp_path_factory.mktemp("exp")


@pytest.fixture(scope="module")
def calibration(out) -> Path:
    """A calibration made on an empty belt (the learning-curve run's, or a fresh one)."""
    cal = out / "lc" / "calibration.json"
    if not cal.exists():
        r = _call("-c", "import sys; from pathlib import Path; from tools import experiment "
                  "as ex; ex.calibration_for(Path(sys.argv[1]), None, 0, {})", str(out / "cal"))
        assert r.returncode == 0, r.stderr[-2000:]
        cal = out / "cal" / "calibration.json"
    return cal


def test_learning_curve_quick_calibrates_on_an_empty_belt(out):
    # a calibration lying in --out from an earlier invocation is not read
    (out / "lc").mkdir()
    (out / "lc" / "calibration.json").write_text("{}")
    res, _ = _run("tools/learning_curve.py", "--quick", "--out", str(out / "lc"))
    assert res["calibration"] == {"source": "empty belt", "objects": 0}
    assert set(res["runs"]) == {"stage1", "every-100", "every-10s"}
    for name, run in res["runs"].items():
        assert run["fault"] is None, run
        assert run["attempts"] == 30 and run["ended"] == "max_picks"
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
    assert json.loads((out / "lc" / "calibration.json").read_text()) != {}


def test_clean_conveyor_quick_calibrates_on_an_empty_belt_and_counts_add_up(out):
    # calibration files in --out and in its parent are not read: the daemon could
    # not use these, and would make no attempt
    (out / "cc").mkdir()
    for d in (out, out / "cc"):
        (d / "calibration.json").write_text("{}")
    res, _ = _run("tools/clean_conveyor.py", "--quick", "--out", str(out / "cc"))
    assert res["calibration"] == {"source": "empty belt", "objects": 0}
    assert res["on_working_at_first_attempt"] == res["objects"] == 6   # the pile intact
    assert res["fault"] is None, res
    assert res["in_chute"] + res["lost"] + res["left"] == res["objects"] == 6
    assert res["attempts"] >= 1
    rows = list(csv.DictReader((out / "cc" / "attempts.csv").read_text().splitlines()))
    assert len(rows) == res["attempts"]
    assert (out / "cc" / "snapshots.png").read_bytes()[:4] == b"\x89PNG"


@pytest.mark.parametrize("tool", ["tools/clean_conveyor.py", "tools/learning_curve.py"])
def test_a_missing_calibration_file_is_refused(tool, tmp_path):
    r = _call(tool, "--quick", "--calibration", str(tmp_path / "none.json"),
              "--out", str(tmp_path / "o"))
    assert r.returncode == 2                                     # argparse's error
    assert "--calibration" in r.stderr and "no such file" in r.stderr
    assert not (tmp_path / "o").exists()                         # nothing ran


def test_clean_conveyor_refuses_a_pile_gone_before_the_first_pick(out, calibration):
    # most of the pile lies past the working area before picking begins (as if
    # the belt had carried it off): the picker still makes attempts on the rest
    r = _call("tools/clean_conveyor.py", "--quick", "--calibration", str(calibration),
              "--set", "sim.world.pile_region=[[1.3, 2.3], [0.2, 0.8]]",
              "--out", str(out / "gone"))
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "refused" in r.stderr and "of 6 objects were on the working area" in r.stderr
    assert _no_json(r.stdout) and "in chute" not in r.stdout
    assert not (out / "gone" / "attempts.csv").exists()


def test_clean_conveyor_refusal_rule():
    sys.path.insert(0, str(ROOT / "tools"))
    import clean_conveyor as cc

    assert "no attempt" in cc.refusal(0, None, 80)
    assert "71 of 80" in cc.refusal(3, 71, 80)                   # 88.75 % < 90 %
    assert cc.refusal(3, 72, 80) is None
    assert cc.refusal(1, 6, 6) is None and cc.refusal(1, 5, 6) is not None


def test_learning_curve_refuses_a_schedule_without_attempts(tmp_path):
    # a calibration the daemon cannot use: it neither calibrates with the pile on
    # the belt nor picks; the run made no attempt and is no result
    bad = tmp_path / "bad.json"
    bad.write_text('{"not": "a calibration"}')
    r = _call("tools/learning_curve.py", "--quick", "--schedules", "stage1",
              "--calibration", str(bad), "--out", str(tmp_path / "o"))
    assert r.returncode == 1, r.stdout[-2000:] + r.stderr[-2000:]
    assert "refused: schedule stage1 made no attempt" in r.stderr
    assert _no_json(r.stdout)
    assert (tmp_path / "o" / "stage1" / "calibration.json").read_text() == bad.read_text()
    assert not (tmp_path / "o" / "stage1.csv").exists()


MIXES = sorted((ROOT / "config").glob("objects-*.toml"))


def _shares(mix) -> dict[str, float]:
    tot = sum(k.share for k in mix.kinds.values())
    return {n: k.share / tot for n, k in mix.kinds.items() if k.share > 0}


def test_there_are_at_least_two_more_mixes():
    assert len(MIXES) >= 2, MIXES


@pytest.mark.parametrize("path", MIXES, ids=lambda p: p.stem)
def test_object_mix_differs_from_the_default_and_lands_on_the_belt(path):
    from drivers.sim.waste import ObjectMix
    from drivers.sim.world import World

    default, mix = ObjectMix.load(), ObjectMix.load(path)
    a, b = _shares(default), _shares(mix)
    assert max(abs(a.get(k, 0.0) - b.get(k, 0.0)) for k in a.keys() | b.keys()) >= 0.05
    assert sum(mix.kinds[k].size != default.kinds[k].size
               for k in mix.kinds.keys() & default.kinds.keys()) >= 3          # sizes
    assert mix.piles != default.piles
    w = World(seed=0, objects=mix)
    try:
        where = w.count_where()
        assert sum(where.values()) == mix.count
        assert where.get("working", 0) >= 0.9 * mix.count, where
    finally:
        w.close()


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
