"""Waypoint files, the paper's interpolation, and generated loops (free space, closure, overlap)."""

import numpy as np
import pytest
from scipy import ndimage

from cocol_dist.data.floorplan import (
    generate_floorplan,
    load_floorplan,
    normalized_to_world,
    save_floorplan,
    world_to_pixel,
)
from cocol_dist.data.lidar import Lidar2D
from cocol_dist.data.trajectories import (
    generate_trajectories,
    interpolate,
    load_waypoints,
    path_overlap,
    save_waypoints,
)

SEEDS = (0, 1, 2)
#: Interpolated poses keep half the default clearance (1% of 540 px) to the nearest wall pixel.
MARGIN = 0.5 * 5.4


@pytest.fixture(scope="module")
def plans():
    return {seed: generate_floorplan(seed=seed) for seed in SEEDS}


@pytest.fixture(scope="module")
def trajectories(plans):
    return {
        (seed, scenario): generate_trajectories(plans[seed], robots=7, scenario=scenario, seed=seed)
        for seed in SEEDS
        for scenario in ("low", "high")
    }


def poses_of(waypoints, shape):
    return interpolate(normalized_to_world(waypoints, shape))


# -------------------------------------------------------------------------------------- interpolation


def test_interpolate_matches_paper_counts():
    t = np.linspace(0, 2 * np.pi, 82)
    loop = np.column_stack([np.cos(t), np.sin(t)])
    loop[-1] = loop[0]
    poses = interpolate(loop)
    assert poses.shape == (30 * 81, 2)  # the paper's 2430 scans for 82 waypoints
    np.testing.assert_allclose(poses[0], loop[0])
    np.testing.assert_allclose(poses[-1], loop[-1])
    np.testing.assert_allclose(np.hypot(*poses.T), 1.0, atol=1e-4)
    open_loop = loop[:-1]  # closed automatically
    np.testing.assert_allclose(interpolate(open_loop), poses)
    assert interpolate(loop, points_per_segment=5).shape == (5 * 81, 2)
    with pytest.raises(ValueError, match="at least 4"):
        interpolate(loop[:2])  # closed: 3 points


# ------------------------------------------------------------------------------------- waypoint files


def test_waypoint_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    loops = [rng.uniform(-1, 1, (k, 2)) for k in (5, 9, 12)]
    paths = save_waypoints(loops, tmp_path / "paths")
    assert [p.name for p in paths] == ["1.npy", "2.npy", "3.npy"]
    for got, want in zip(load_waypoints(tmp_path / "paths"), loops):
        np.testing.assert_array_equal(got, want)
    assert len(load_waypoints(tmp_path / "paths", robots=2)) == 2


def test_waypoint_file_errors_name_the_file(tmp_path):
    good = np.zeros((6, 2))
    np.save(tmp_path / "1.npy", good)
    with pytest.raises(FileNotFoundError, match=r"2\.npy"):
        load_waypoints(tmp_path, robots=2)
    np.save(tmp_path / "3.npy", good)
    with pytest.raises(FileNotFoundError, match=r"missing 2\.npy"):
        load_waypoints(tmp_path)
    for bad, message in (
        (np.zeros((6, 3)), r"shape \(K, 2\)"),
        (np.full((6, 2), 1.5), r"\[-1, 1\]"),
        (np.zeros((3, 2)), "at least 4"),
    ):
        np.save(tmp_path / "2.npy", bad)
        with pytest.raises(ValueError, match=r"2\.npy.*" + message):
            load_waypoints(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such directory"):
        load_waypoints(tmp_path / "nowhere")
    with pytest.raises(FileExistsError, match=r"3\.npy"):
        save_waypoints([good, good], tmp_path)  # would leave a stale third robot


# ----------------------------------------------------------------------------------- generated loops


@pytest.mark.parametrize("scenario", ["low", "high"])
@pytest.mark.parametrize("seed", SEEDS)
def test_generated_loops_stay_in_free_space(plans, trajectories, seed, scenario):
    plan = plans[seed]
    lidar = Lidar2D(plan)
    wall_distance = ndimage.distance_transform_edt(plan.occupancy == 0)
    loops = trajectories[(seed, scenario)]
    assert len(loops) == 7
    for waypoints in loops:
        assert waypoints.ndim == 2 and waypoints.shape[1] == 2 and len(waypoints) >= 4
        assert np.abs(waypoints).max() <= 1.0
        np.testing.assert_array_equal(waypoints[0], waypoints[-1])  # closed loop
        poses = poses_of(waypoints, plan.shape)
        lidar.check_free(poses)  # density < 0.5 everywhere, or ValueError
        rc = world_to_pixel(poses, plan.shape).T
        assert ndimage.map_coordinates(wall_distance, rc, order=1).min() >= MARGIN
        step = np.hypot(*np.diff(poses, axis=0).T)
        assert step.max() < 3.0  # no jumps: consecutive scans are close


@pytest.mark.parametrize("seed", SEEDS)
def test_low_overlaps_more_than_high(plans, trajectories, seed):
    shape = plans[seed].shape
    low = path_overlap(trajectories[(seed, "low")], shape)
    high = path_overlap(trajectories[(seed, "high")], shape)
    assert low.shape == high.shape == (7,)
    assert low.mean() > 0.8 and high.mean() < 0.3
    assert low.min() > high.max()


@pytest.mark.parametrize("scenario", ["low", "high"])
def test_every_room_is_visited(plans, trajectories, scenario):
    plan = plans[0]
    poses = np.vstack([poses_of(w, plan.shape) for w in trajectories[(0, scenario)]])
    rc = world_to_pixel(poses, plan.shape)
    for r0, c0, r1, c1 in plan.rooms:
        inside = (rc[:, 0] >= r0) & (rc[:, 0] < r1) & (rc[:, 1] >= c0) & (rc[:, 1] < c1)
        assert inside.any(), f"room {(r0, c0, r1, c1)} is not visited"


def test_generation_is_deterministic(plans, trajectories):
    again = generate_trajectories(plans[0], robots=7, scenario="low", seed=0)
    for a, b in zip(again, trajectories[(0, "low")]):
        np.testing.assert_array_equal(a, b)
    other = generate_trajectories(plans[0], robots=7, scenario="low", seed=5)
    assert any(len(a) != len(b) or not np.array_equal(a, b) for a, b in zip(other, again))


def test_loaded_png_plan_uses_free_space_regions(tmp_path, plans):
    save_floorplan(plans[1], tmp_path / "plan.png")
    occupancy = load_floorplan(tmp_path / "plan.png")  # no room list: watershed regions
    lidar = Lidar2D(occupancy)
    overlap = {}
    for scenario in ("low", "high"):
        loops = generate_trajectories(occupancy, robots=5, scenario=scenario)
        assert len(loops) == 5
        for waypoints in loops:
            np.testing.assert_array_equal(waypoints[0], waypoints[-1])
            lidar.check_free(poses_of(waypoints, occupancy.shape))
        overlap[scenario] = path_overlap(loops, occupancy.shape).mean()
    assert overlap["low"] > overlap["high"]


def test_scans_per_robot_target(plans):
    loops = generate_trajectories(plans[2], robots=4, scenario="low", scans_per_robot=2430)
    scans = np.array([len(poses_of(w, plans[2].shape)) for w in loops])
    assert np.all(np.abs(scans - 2430) <= 0.1 * 2430), scans


def test_more_robots_than_rooms():
    plan = generate_floorplan(seed=0, size=(200, 280), min_room=50, max_room=200)
    assert len(plan.rooms) < 7
    loops = generate_trajectories(plan, robots=7, scenario="high")
    lidar = Lidar2D(plan)
    for waypoints in loops:
        lidar.check_free(poses_of(waypoints, plan.shape))


def test_argument_errors(plans):
    with pytest.raises(ValueError, match="scenario"):
        generate_trajectories(plans[0], scenario="medium")
    with pytest.raises(ValueError, match="robots"):
        generate_trajectories(plans[0], robots=0)
    with pytest.raises(ValueError, match="clearance"):
        generate_trajectories(plans[0], clearance=100.0)
