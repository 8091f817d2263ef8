"""tools/bench_sim.py measures the belt running, and the belt frame is what makes it fast."""

from __future__ import annotations

import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools"))
import bench_sim


def test_bench_reports_the_running_belt_and_the_belt_frame_beats_the_slab(capsys):
    # one run, both belt models on the same pile, so the ratio holds on a
    # loaded machine: measured 7x (11.3 vs 1.6 real-time) on 80 objects;
    # here 40 objects, 2 picks per phase, held to 2x
    slab = "slab belt + sleep + freeze"
    rc = bench_sim.main(["--picks", "2", "--repeats", "1", "--objects", "40", "--idle", "1",
                         "--config", slab, "--config", bench_sim.DEFAULT])
    assert rc == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    for k in ("realtime_factor", "realtime_factor_belt", "belt_realtime_factor", "pick_wall_s",
              "render_s"):
        assert out[k] > 0, k
    cfg = out["configs"]
    assert out["realtime_factor_belt"] == cfg[bench_sim.DEFAULT]["realtime_factor_belt"]
    assert cfg[bench_sim.DEFAULT]["realtime_factor_belt"] > 2 * cfg[slab]["realtime_factor_belt"]
