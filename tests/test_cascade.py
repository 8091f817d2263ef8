"""The cascade: cheap features, the distiller, and the planner scoring every handle."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.stats import spearmanr
from synthetic import Box, oblique_camera, random_pile, render_boxes, true_heightmap

from zenpickd.gripper import GripperModel
from zenpickd.perception.cascade import (
    ACROSS,
    BOX,
    CHEAP_NAMES,
    OUTSIDE,
    Distiller,
    box_means,
    cheap_features,
)
from zenpickd.perception.grid import Grid
from zenpickd.perception.handles import WEIGHT_CAP, find_handles
from zenpickd.perception.pipeline import Planner

GRID = Grid()
GRIPPER = GripperModel()
THICK = GRIPPER.thickness_cells * GRIPPER.cell


@settings(max_examples=30, deadline=None)
@given(ny=st.integers(1, 12), nx=st.integers(1, 12), r=st.integers(0, 3),
       seed=st.integers(0, 1000))
def test_box_means_are_clipped_box_averages(ny, nx, r, seed):
    a = np.random.default_rng(seed).random((ny, nx))
    want = np.array([[a[max(i - r, 0):i + r + 1, max(j - r, 0):j + r + 1].mean()
                      for j in range(nx)] for i in range(ny)])
    np.testing.assert_allclose(box_means(a, r), want, atol=1e-12)


def reference_cheap(hm, unknown, grid, handles, top):
    """CHEAP_NAMES written out, one handle at a time."""
    bh, bu = box_means(hm, BOX), box_means(unknown.astype(float), BOX)
    out = []
    for n in range(len(handles)):
        h = handles.row(n)
        u = np.array([np.cos(h["angle"]), np.sin(h["angle"])])
        v = np.array([-u[1], u[0]])
        half = 0.5 * h["opening"]
        along = [-(half + THICK + OUTSIDE), -(half + 0.5 * THICK), 0.0, half + 0.5 * THICK,
                 half + THICK + OUTSIDE]

        def cell(p):
            i = int(np.floor((p[1] - grid.y0) / grid.cell))
            j = int(np.floor((p[0] - grid.x0) / grid.cell))
            return min(max(i, 0), grid.ny - 1), min(max(j, 0), grid.nx - 1)

        c = np.array([h["x"], h["y"]])
        row = [h["opening"], h["z"], min(h["weight"], WEIGHT_CAP), top[n] - h["z"]]
        row += [bh[cell(c + a * u + b * v)] - h["z"] for b in ACROSS for a in along]
        row += [bu[cell(c + a * u)] for a in along[1:4]]
        out.append(row)
    return np.asarray(out, np.float32).reshape(-1, len(CHEAP_NAMES))


def test_cheap_features_are_the_documented_lookups():
    rng = np.random.default_rng(1)
    hm = true_heightmap(random_pile(rng, 15, GRID, margin=0.0), GRID).astype(np.float32)
    unknown = rng.random(GRID.shape) < 0.1
    H, top = find_handles(hm, GRID, GRIPPER, unknown=unknown, merge_rows=True, with_top=True)
    H, top = H.take(np.arange(0, len(H), 7)), top[::7]
    got = cheap_features(hm, unknown, GRID, THICK, H, top)
    assert got.shape == (len(H), len(CHEAP_NAMES)) and len(H) > 100
    np.testing.assert_allclose(got, reference_cheap(hm, unknown, GRID, H, top), atol=1e-6)


class ZModel:
    """A model that likes tall handles: score = z (last feature) / 0.3."""

    def __init__(self, sign: float = 1.0):
        self.sign = sign

    def score(self, x):
        s = x[:, -1] / 0.3
        return np.clip(s if self.sign > 0 else 1.0 - s, 0, 1)


def pile_frame(seed: int = 0, boxes: int = 12):
    cam = oblique_camera()
    bx = random_pile(np.random.default_rng(seed), boxes, GRID)
    return cam, render_boxes(bx, cam, noise_rng=np.random.default_rng(seed + 1))


def test_distiller_learns_the_model_and_follows_a_new_one():
    cam, depth = pile_frame()
    pl = Planner(cam.calibration(), GRID, GRIPPER, cascade=True)
    m1 = ZModel(+1)
    for s in range(3):                                      # fill and fit
        pl.plan(depth, m1, np.random.default_rng(s))
    d = pl.distiller
    assert d.ready(m1) and not d.ready(ZModel(+1))
    p = pl.plan(depth, m1, np.random.default_rng(9))
    assert p.cheap_scores is not None and p.cheap_scores.shape == (len(p.handles),)
    assert spearmanr(p.cheap_scores, p.handles.z).statistic > 0.8
    # a model that likes low handles: the kept rows are scored again, the ranking flips
    m2 = ZModel(-1)
    p2 = pl.plan(depth, m2, np.random.default_rng(10))
    assert p2.cheap_scores is None                          # fitted for m1, not m2 yet
    assert d.ready(m2)                                      # refitted after this plan
    p3 = pl.plan(depth, m2, np.random.default_rng(11))
    assert spearmanr(p3.cheap_scores, p3.handles.z).statistic < -0.8
    d.forget()
    assert not d.ready(m2)
    with pytest.raises(RuntimeError, match="before a fit"):
        d.predict(np.zeros((1, len(CHEAP_NAMES)), np.float32))


def test_the_cascade_finds_the_model_best_among_every_handle():
    """With a model that likes tall handles, the cascade's choices are among the
    top 0.1 % of all closed handles by it; the 200-handle sample's are not."""
    cam, depth = pile_frame(3, 25)
    casc = Planner(cam.calibration(), GRID, GRIPPER, cascade=True)
    samp = Planner(cam.calibration(), GRID, GRIPPER)
    m = ZModel(+1)
    for s in range(2):
        casc.plan(depth, m, np.random.default_rng(s))
    got, sampled = [], []
    for s in range(5, 9):
        pc = casc.plan(depth, m, np.random.default_rng(s))
        below = pc.handles.z < pc.chosen["z"] - 1e-9
        got.append(below.mean())
        sampled.append(np.mean(pc.handles.z < samp.plan(
            depth, m, np.random.default_rng(s)).chosen["z"] - 1e-9))
    assert min(got) > 0.999 and np.mean(sampled) < 0.995
    n_extra = len(GRIPPER.extra_openings)
    assert len(pc.candidates) <= (casc.cascade_top + casc.cascade_explore) * n_extra
    assert {"cheap", "distill", "features", "score", "total"} <= set(pc.timings)


def test_without_a_model_the_cascade_planner_is_stage_one():
    cam, depth = pile_frame(4)
    a = Planner(cam.calibration(), GRID, GRIPPER, cascade=True).plan(
        depth, None, np.random.default_rng(3))
    b = Planner(cam.calibration(), GRID, GRIPPER).plan(depth, None, np.random.default_rng(3))
    assert a.choice == b.choice and a.chosen == b.chosen
    assert len(a.candidates) == len(b.candidates)


def test_an_empty_belt_gives_no_handles_through_the_cascade():
    cam = oblique_camera()
    depth = render_boxes([], cam)
    pl = Planner(cam.calibration(), GRID, GRIPPER, cascade=True)
    p = pl.plan(depth, ZModel(), np.random.default_rng(0))
    assert p.choice.reason == "no_handles" and p.chosen is None


def test_one_box_through_the_cascade_is_picked_on_it():
    cam = oblique_camera()
    depth = render_boxes([Box(0.75, 0.5, 0.1, 0.2, 0.1)], cam)
    pl = Planner(cam.calibration(), GRID, GRIPPER, cascade=True)
    for s in range(3):
        p = pl.plan(depth, ZModel(), np.random.default_rng(s))
    assert abs(p.chosen["x"] - 0.75) < 0.08 and abs(p.chosen["y"] - 0.5) < 0.15


def test_cascade_options_are_checked():
    cam = oblique_camera()
    with pytest.raises(ValueError, match="cascade_top"):
        Planner(cam.calibration(), GRID, GRIPPER, cascade=True, cascade_top=0)


def test_picking_config_builds_the_daemons_cascade_planner(tmp_path):
    """[picking] cascade / cascade_top reach the planner the daemon builds."""
    from pathlib import Path

    from drivers.gripper.geometry import FingerGeometry
    from zenpickd import config as cfgmod
    from zenpickd.supervisor import planner_from_config

    root = Path(__file__).resolve().parents[1]
    cfg = cfgmod.load(root / "config" / "sim.toml",
                      {"picking": {"cascade": True, "cascade_top": 120},
                       "cell": {"state_dir": str(tmp_path)}})
    assert cfg.picking.cascade and cfg.picking.cascade_top == 120
    geometry = FingerGeometry(**cfg.gripper_geometry.model_dump())
    calib = oblique_camera().calibration()
    pl = planner_from_config(cfg, calib, geometry)
    assert pl.cascade and pl.cascade_top == 120
    off = cfgmod.load(root / "config" / "sim.toml", {"cell": {"state_dir": str(tmp_path)}})
    assert not planner_from_config(off, calib, geometry).cascade   # default: the sample
    with pytest.raises(Exception, match="cascade_top"):
        cfgmod.load(root / "config" / "sim.toml", {"picking": {"cascade_top": 0}})


def test_distiller_keeps_only_the_last_decisions():
    d = Distiller(keep=2)
    for k in range(5):
        d.add("m", np.zeros((3, len(CHEAP_NAMES))), np.zeros((4, 2), np.float32),
              np.array([0, 0, 1, 2]), np.array([0.1, 0.2, 0.3, float(k)]))
    assert len(d._kept) == 2
    assert d.fit("m", lambda f: np.zeros(len(f))) and d.ready("m")
    assert not d.fit("m", lambda f: np.zeros(len(f)))           # nothing new
