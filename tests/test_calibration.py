"""Calibration: projective fit on an oblique Xtion-like camera, refusals, file, tip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from synthetic import Box, Sphere, oblique_camera, observe_points, render_boxes, render_scene

from zenpickd.calibration import (
    CalibrationError,
    GripperCalibration,
    ProjectiveCalibration,
    detect_sphere,
    detect_tip,
    fit_gripper_opening,
    fit_projective,
    grid_positions,
)

CAM = oblique_camera()          # 40 deg from vertical, 1.6 m up at the belt's side
GRID = grid_positions()


def held_back(rng, n=400):
    """Random gantry points over the working volume, not on the grid."""
    return rng.uniform([0.0, 0.0, 0.0], [1.5, 1.0, 0.4], (n, 3))


def rms(a, b):
    return float(np.sqrt(np.mean(np.sum((a - b) ** 2, axis=1))))


def test_grid_is_5_by_4_by_3():
    assert GRID.shape == (60, 3)
    assert [np.unique(GRID[:, k]).size for k in range(3)] == [5, 4, 3]


def test_exact_camera_is_recovered():
    fit = fit_projective(observe_points(CAM, GRID), GRID)
    P = held_back(np.random.default_rng(0))
    assert rms(fit.apply(CAM.project(P)), P) < 1e-6
    np.testing.assert_allclose(fit.camera_centre(), CAM.centre, atol=1e-6)
    np.testing.assert_allclose(fit.inverse(P), CAM.project(P), atol=1e-5)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_noisy_fit_reproduces_held_back_points_within_2mm(seed):
    rng = np.random.default_rng(seed)
    # Full per-pixel Xtion noise on every tip reading (sigma = 1.4e-3 z'^2 m, up
    # to 8 mm here) plus 0.3 px jitter and 1 mm quantisation: the fit residual is
    # then ~5 mm, so allow it, but the map itself must be accurate.
    obs = observe_points(CAM, GRID, rng, jitter_px=0.3, sigma_coeff=1.4e-3)
    fit = fit_projective(obs, GRID, max_rms=0.01)
    P = held_back(rng)
    assert rms(fit.apply(CAM.project(P)), P) < 0.002
    # the tip's depth is a median over its neighbourhood (~25 px): 1/4 the noise
    obs = observe_points(CAM, GRID, rng, jitter_px=0.3, sigma_coeff=1.4e-3 / 4)
    fit = fit_projective(obs, GRID)
    assert fit.rms < 0.003
    assert rms(fit.apply(CAM.project(P)), P) < 0.001
    assert np.linalg.norm(fit.camera_centre() - CAM.centre) < 0.05


def _refused(match, cam, gan, **kw):
    with pytest.raises(CalibrationError, match=match):
        fit_projective(cam, gan, **kw)


def test_refusals_say_why():
    cam = observe_points(CAM, GRID)
    _refused("at least 8", cam[:7], GRID[:7])
    bad = cam.copy()
    bad[3, 2] = np.nan
    _refused("NaN or inf", bad, GRID)
    _refused(r"shape \(N, 3\)", cam[:, :2], GRID)
    _refused("59 rows", cam[:59], GRID)
    flat = GRID[GRID[:, 2] == GRID[0, 2]]
    _refused("coplanar", observe_points(CAM, flat), flat)
    line = np.column_stack([np.linspace(0.1, 1.4, 20), np.linspace(0.1, 0.9, 20),
                            np.linspace(0.05, 0.3, 20)])
    _refused("collinear", observe_points(CAM, line), line)
    _refused("ill-conditioned", cam, GRID, max_condition=2.0)  # this grid: ~4.6
    shuffled = cam[np.random.default_rng(0).permutation(len(cam))]
    _refused("RMS residual", shuffled, GRID)
    _refused("z' must be > 0", cam * np.array([1, 1, -1]), GRID)


def test_save_load_round_trip(tmp_path):
    fit = fit_projective(observe_points(CAM, GRID, np.random.default_rng(4),
                                        sigma_coeff=3.5e-4), GRID)
    path = tmp_path / "calibration.json"
    fit.save(path)
    back = ProjectiveCalibration.load(path)
    np.testing.assert_array_equal(back.matrix, fit.matrix)
    assert back.rms == fit.rms and back.n_points == 60
    assert [p.name for p in tmp_path.iterdir()] == ["calibration.json"]  # no temp left
    doc = json.loads(path.read_text())
    doc["version"] = 99
    path.write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match="version 99"):
        ProjectiveCalibration.load(path)
    path.write_text("{not json")
    with pytest.raises(CalibrationError, match="not valid JSON"):
        ProjectiveCalibration.load(path)


def _finger_scene(x, y, z_tip, rng):
    """The closed gripper: a 3 x 3 cm finger hanging down to z_tip."""
    finger = Box(x, y, 0.03, 0.03, 0.8, z0=z_tip)
    bg = render_boxes([], CAM, noise_rng=rng)
    img = render_boxes([finger], CAM, noise_rng=rng)
    # truth: centre of the finger's lowest visible edge (face toward the camera)
    truth = CAM.project(np.array([[x, y - 0.015, z_tip]]))[0]
    return img, bg, truth


@pytest.mark.parametrize("pos", [(0.3, 0.2, 0.05), (0.75, 0.5, 0.2), (1.3, 0.9, 0.35)])
def test_detect_tip_finds_lowest_point(pos):
    img, bg, truth = _finger_scene(*pos, np.random.default_rng(5))
    u, v, z = detect_tip(img, bg)
    assert np.hypot(u - truth[0], v - truth[1]) < 2.0
    assert abs(z - truth[2]) < 0.01


def test_detect_tip_without_gripper_refuses():
    bg = render_boxes([], CAM, noise_rng=np.random.default_rng(6))
    with pytest.raises(CalibrationError, match="no foreground"):
        detect_tip(bg, bg)
    img = bg.copy()
    img[300:305, 300:305] -= 0.2          # 5 x 5 px speck, below min_pixels
    with pytest.raises(CalibrationError, match="pixels, need >= 30"):
        detect_tip(img, bg, min_pixels=30)


def _sphere_scene(x, y, z, rng, finger_width=0.01):
    """The calibration sphere (r = 25 mm) hanging 5 mm below a square rod (its
    clip, or the fingers' narrow tip) ``finger_width`` m wide."""
    r = 0.025
    s = Sphere(x, y, z, r)
    finger = Box(x, y, finger_width, finger_width, 0.8, z0=z + r + 0.005)
    bg = render_boxes([], CAM, noise_rng=rng)
    img = render_scene([finger], [s], CAM, noise_rng=rng)
    return img, bg, s


SPHERE_POSITIONS = [(0.3, 0.2, 0.05), (0.75, 0.5, 0.2), (1.3, 0.9, 0.35), (1.0, 0.1, 0.4)]


def _sphere_errors(pos, rng):
    img, bg, s = _sphere_scene(*pos, rng)
    u, v, z = detect_sphere(img, bg, radius=s.r)
    truth = CAM.project(np.array([[s.x, s.y, s.z]]))[0]
    return np.hypot(u - truth[0], v - truth[1]), abs(z - s.front_depth(CAM))


@pytest.mark.parametrize("pos", SPHERE_POSITIONS)
def test_detect_sphere_finds_centre_projection_and_front_surface(pos):
    px, dz = _sphere_errors(pos, None)            # noise-free render
    assert px < 0.5 and dz < 0.002


def test_detect_sphere_under_xtion_noise():
    # per-pixel noise sigma = 1.4e-3 z'^2 (~5 mm here) on a disc of ~150 px:
    # single frames scatter by a few tenths of a pixel; on average well inside
    e = np.array([_sphere_errors(pos, np.random.default_rng(seed))
                  for seed in (7, 8) for pos in SPHERE_POSITIONS])
    assert e[:, 0].mean() < 0.5 and e[:, 0].max() < 1.0
    assert e[:, 1].mean() < 0.001 and e[:, 1].max() < 0.002


def test_detect_sphere_ignores_a_wide_finger_and_refuses_a_cut_sphere():
    # a finger 1.2 sphere radii wide right above it hides part of the upper rim:
    # the robust rim fit still puts the centre within a pixel
    img, bg, s = _sphere_scene(0.75, 0.5, 0.2, None, finger_width=0.03)
    u, v, _ = detect_sphere(img, bg, radius=s.r)
    truth = CAM.project(np.array([[s.x, s.y, s.z]]))[0]
    assert np.hypot(u - truth[0], v - truth[1]) < 1.0
    # the sphere half out of the image at the left edge
    x_edge = CAM.backproject(np.array([[0.0, truth[1], truth[2]]]))[0, 0]
    img, bg, s = _sphere_scene(x_edge, 0.5, 0.2, None)
    with pytest.raises(CalibrationError, match="image border"):
        detect_sphere(img, bg, radius=s.r)
    with pytest.raises(CalibrationError, match="no foreground"):
        detect_sphere(bg, bg, radius=0.025)


def test_gripper_opening_fit():
    raw = np.array([100.0, 400.0, 700.0, 1000.0])
    opening = 0.0003 * raw - 0.01
    cal = fit_gripper_opening(opening, raw)
    assert cal.sensor_to_opening(550.0) == pytest.approx(0.155)
    assert cal.opening_to_command(0.155) == pytest.approx(550.0)
    with pytest.raises(CalibrationError, match="2 distinct"):
        fit_gripper_opening([0.1, 0.1], [5.0, 5.0])
    assert GripperCalibration(yaw_offset=0.1).command_yaw(0.5) == pytest.approx(0.6)
