"""Lidar2D against hand-computable geometry and a direct per-beam transcription of the paper's loop."""

import numpy as np
import pytest

from cocol_dist.data.floorplan import generate_floorplan, grid_axes, pixel_to_world
from cocol_dist.data.lidar import Lidar2D, random_free_poses

ROWS, COLS, BORDER = 200, 300, 3
WALL_COL, WALL_THICKNESS = 180, 4
#: angles = linspace(-pi, pi, 20, endpoint=False): beam 10 points along +x, beam 5 along -y.
BEAM_PLUS_X, BEAM_MINUS_Y = 10, 5


@pytest.fixture(scope="module")
def wall_lidar():
    """Free except a 3 px border and a vertical wall at columns 180-183."""
    occ = np.zeros((ROWS, COLS))
    occ[:BORDER, :] = occ[-BORDER:, :] = occ[:, :BORDER] = occ[:, -BORDER:] = 1
    occ[:, WALL_COL: WALL_COL + WALL_THICKNESS] = 1
    return Lidar2D(occ)


@pytest.fixture(scope="module")
def plan():
    return generate_floorplan(seed=0)


def test_defaults_follow_the_paper(wall_lidar):
    assert wall_lidar.beam_length == pytest.approx(0.2 * COLS)
    np.testing.assert_allclose(wall_lidar.angles, np.linspace(-np.pi, np.pi, 20, endpoint=False))
    assert wall_lidar.angles[BEAM_PLUS_X] == 0.0
    assert wall_lidar.angles[BEAM_MINUS_Y] == pytest.approx(-np.pi / 2)
    assert wall_lidar.points_per_scan == 500


def test_beam_hits_wall_at_expected_distance(wall_lidar):
    pose = pixel_to_world([100, 150], (ROWS, COLS))  # 30 px left of the wall, within the 60 px beam
    scan = wall_lidar.scan(pose)
    assert scan.shape == (1, 500, 3)
    beam = scan[0].reshape(20, 25, 3)[BEAM_PLUS_X]
    face_x = pixel_to_world([100, WALL_COL - 0.5], (ROWS, COLS))[0]  # density crosses 0.5 here
    assert abs(beam[-1, 0] - face_x) <= 1.5
    np.testing.assert_allclose(beam[:, 1], pose[1])  # the beam stays on its row
    np.testing.assert_allclose(beam[0, :2], pose)  # p included
    np.testing.assert_allclose(np.diff(beam[:, 0]), (beam[-1, 0] - pose[0]) / 24)  # uniform
    assert beam[-1, 2] == 1.0 and (beam[:-1, 2] == 0).all()


def test_beam_in_open_space_spans_beam_length(wall_lidar):
    pose = pixel_to_world([100, 150], (ROWS, COLS))
    beam = wall_lidar.scan(pose)[0].reshape(20, 25, 3)[BEAM_MINUS_Y]  # 60 px up: free (border at 3)
    expected = pose + np.linspace(0, 1, 25)[:, None] * np.array([0.0, -wall_lidar.beam_length])
    np.testing.assert_allclose(beam[:, :2], expected, atol=1e-9)
    assert np.hypot(*(beam[-1, :2] - beam[0, :2])) == pytest.approx(wall_lidar.beam_length)
    assert (beam[:, 2] == 0).all()


def reference_scan(lidar, pos):
    """The paper's Lidar2D.scan, one beam at a time (spec §4.2), with labels rounded at 0.5."""
    ev = lidar.density.spline.ev
    rows = []
    for angle in lidar.angles:
        beam = lidar.beam_length * np.array([np.cos(angle), np.sin(angle)])
        coarse = pos + np.linspace(0, 1, 50)[:, None] * beam
        k = np.argmax(ev(coarse[:, 0], coarse[:, 1]) >= 0.5)
        if k == 0:
            pts = pos + np.linspace(0, 1, 25)[:, None] * beam
        else:
            fine = coarse[k - 1] + np.linspace(0, 1, 3)[:, None] * (coarse[k] - coarse[k - 1])
            c = fine[np.argmax(ev(fine[:, 0], fine[:, 1]) >= 0.5)]
            pts = pos + np.linspace(0, 1, 25)[:, None] * (c - pos)
        rows.append(np.column_stack([pts, ev(pts[:, 0], pts[:, 1]) >= 0.5]))
    return np.vstack(rows)


def test_vectorised_scan_equals_paper_loop(plan):
    lidar = Lidar2D(plan)
    poses = random_free_poses(lidar, 40, np.random.default_rng(3))
    scans = lidar.scan(poses)
    assert scans.shape == (40, 500, 3)
    for k in range(len(poses)):
        np.testing.assert_allclose(scans[k], reference_scan(lidar, poses[k]), rtol=0, atol=1e-9)
    np.testing.assert_array_equal(lidar.scan(poses[7])[0], scans[7])


def test_scan_invariants_on_a_plan(plan):
    lidar = Lidar2D(plan)
    poses = random_free_poses(lidar, 200, np.random.default_rng(0))
    beams = lidar.scan(poses).reshape(200, 20, 25, 3)
    assert set(np.unique(beams[..., 2])) <= {0.0, 1.0}
    np.testing.assert_allclose(beams[:, :, 0, :2], np.repeat(poses[:, None], 20, axis=1))
    assert (beams[:, :, 0, 2] == 0).all()
    length = np.hypot(*(beams[:, :, -1, :2] - beams[:, :, 0, :2]).transpose(2, 0, 1))
    hit = length < lidar.beam_length - 1e-9
    assert hit.mean() > 0.5  # rooms are smaller than the 108 px beam
    assert (beams[:, :, -1, 2][hit] == 1).all()  # the collision point is occupied
    # the plan is enclosed, so beams never end outside the image
    xs, ys = grid_axes(plan.shape)
    assert np.abs(beams[..., 0]).max() <= xs[-1] and np.abs(beams[..., 1]).max() <= ys[-1]


def test_scan_inside_wall_raises(plan):
    lidar = Lidar2D(plan)
    inside = pixel_to_world([0, 0], plan.shape)  # the outside of the building is occupied
    free = random_free_poses(lidar, 1, np.random.default_rng(0))[0]
    with pytest.raises(ValueError, match=r"pose 1 \(x=-270\.00, y=-200\.00\).*inside a wall"):
        lidar.scan(np.stack([free, inside]))
    with pytest.raises(ValueError, match="shape"):
        lidar.scan(np.zeros((3, 3)))


def test_random_free_poses(plan):
    lidar = Lidar2D(plan)
    a = random_free_poses(plan, 300, np.random.default_rng(5))
    b = random_free_poses(lidar, 300, np.random.default_rng(5))
    np.testing.assert_array_equal(a, b)
    assert a.shape == (300, 2)
    assert np.isin(a[:, 0], lidar.xs).all() and np.isin(a[:, 1], lidar.ys).all()
    assert (lidar.density(a[:, 0], a[:, 1]) < 0.5).all()
    assert not np.array_equal(a, random_free_poses(plan, 300, np.random.default_rng(6)))
    with pytest.raises(ValueError, match="occupied"):
        random_free_poses(np.ones((10, 10)), 5, np.random.default_rng(0))
