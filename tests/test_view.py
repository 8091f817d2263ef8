"""The gripper hiding the working area: known geometry, and the sim's camera."""

import numpy as np

from zenpickd.perception.view import hides_the_grid

GRID = (0.0, 1.5, 0.0, 1.0)
CAM = np.array([0.75, -0.65, 1.75])        # the sim's camera: oblique, from -y


def test_a_gripper_between_the_camera_and_the_belt_hides_it_though_outside_the_grid():
    # x, y outside the grid (by more than the old 0.12 m margin) but on the camera's rays
    tip = CAM + 0.5 * (np.array([0.75, 0.2, 0.0]) - CAM)
    assert tip[1] < GRID[2] - 0.12
    assert hides_the_grid(CAM, GRID, tuple(tip))


def test_a_gripper_behind_the_area_or_far_beside_it_hides_nothing():
    assert not hides_the_grid(CAM, GRID, (0.75, 1.3, 0.45))     # the sim's chute
    assert not hides_the_grid(CAM, GRID, (3.5, 0.5, 0.6))       # far to the side
    assert hides_the_grid(CAM, GRID, (0.75, 0.5, 0.45))         # over the belt


def test_the_lattice_answer_equals_dense_ray_marching():
    rng = np.random.default_rng(0)
    for _ in range(200):
        tip = (rng.uniform(-1, 2.5), rng.uniform(-1.5, 2.0), rng.uniform(0.1, 1.2))
        got = hides_the_grid(CAM, GRID, tip, n=4)
        # brute force: march every lattice point's ray beyond the point in small steps
        s = np.linspace(-1, 1, 4)
        pts = np.array([(tip[0] + 0.15 * a, tip[1] + 0.15 * b, z)
                        for a in s for b in s for z in np.linspace(tip[2] - 0.3,
                                                                   tip[2] + 0.3, 4)])
        t = np.linspace(1.0, 6.0, 5001)[None, :, None]
        ray = CAM + t * (pts[:, None, :] - CAM)
        inside = ((ray[..., 0] >= GRID[0]) & (ray[..., 0] <= GRID[1])
                  & (ray[..., 1] >= GRID[2]) & (ray[..., 1] <= GRID[3])
                  & (ray[..., 2] >= 0.0) & (ray[..., 2] <= 0.4))
        want = bool(inside.any())
        assert got == want, tip
