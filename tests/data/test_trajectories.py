"""Waypoint files, the paper's interpolation, and generated loops (free space, closure, overlap)."""

from pathlib import Path

import numpy as np
import pytest
from scipy import ndimage
from scipy.spatial.distance import directed_hausdorff

from cocol_dist.data.floorplan import (
    generate_floorplan,
    load_floorplan,
    normalized_to_world,
    save_floorplan,
    world_to_pixel,
)
from cocol_dist.data.lidar import Lidar2D
from cocol_dist.data.trajectories import (
    coverage,
    generate_trajectories,
    interpolate,
    load_waypoints,
    path_overlap,
    save_waypoints,
)

SEEDS = (0, 1, 2)
#: The paper's building (experiment-spec §4.1), beside the checkout.
SHARED_PLAN = Path(__file__).resolve().parents[3] / "shared" / "data" / "floorplans" / "cubicasa-32"
if not SHARED_PLAN.is_dir():
    SHARED_PLAN = Path("/work/shared/data/floorplans/cubicasa-32")
needs_real_plan = pytest.mark.skipif(
    not (SHARED_PLAN / "floor_img.png").is_file(), reason=f"no CubiCasa plan at {SHARED_PLAN}"
)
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
    # the task's default: seven robots, about 2,430 scans each. A route with more corners than
    # 2,430 / 30 waypoints can hold gets more (the corners need them): the small generated plan's
    # low-heterogeneity tours pass many small rooms (the real plan is within 10%: check_usable)
    for scenario, above in (("high", 0.1), ("low", 0.35)):
        loops = generate_trajectories(plans[2], robots=7, scenario=scenario, scans_per_robot=2430)
        scans = np.array([len(poses_of(w, plans[2].shape)) for w in loops])
        assert np.all(scans >= 0.9 * 2430) and np.all(scans <= (1 + above) * 2430), (scenario, scans)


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


# --------------------------------------------------------------------------- the paper's real building


@pytest.fixture(scope="module")
def real_plan():
    return load_floorplan(SHARED_PLAN / "floor_img.png", border_width=30)  # the paper's border


@pytest.fixture(scope="module")
def real_paths(real_plan):
    return {
        scenario: generate_trajectories(real_plan, robots=7, scenario=scenario, seed=0, scans_per_robot=2430)
        for scenario in ("low", "high")
    }


def check_usable(occupancy, loops, scans=None, distinct=0.05):
    """Closed, collision-free (density < 0.5 and half the 1% clearance at every scan; consecutive scans
    closer than twice that margin, so the straight line between two keeps sqrt(margin² − (step/2)²)
    > 0 from every wall), pairwise distinct (symmetric Hausdorff distance above ``distinct`` of the
    larger side)."""
    side = max(occupancy.shape)
    margin = 0.5 * max(3.0, 0.01 * side)
    lidar = Lidar2D(occupancy)
    wall_distance = ndimage.distance_transform_edt(occupancy == 0)
    poses = [poses_of(w, occupancy.shape) for w in loops]
    for k, (w, p) in enumerate(zip(loops, poses)):
        np.testing.assert_array_equal(w[0], w[-1])
        lidar.check_free(p)
        assert ndimage.map_coordinates(wall_distance, world_to_pixel(p, occupancy.shape).T, order=1).min() >= margin
        step = np.hypot(*np.diff(np.vstack([p, p[:1]]), axis=0).T)
        assert step.max() < 2 * margin, (k, step.max())
        halfway = 0.5 * (p + np.roll(p, -1, axis=0))
        assert ndimage.map_coordinates(wall_distance, world_to_pixel(halfway, occupancy.shape).T, order=1).min() > 0
        if scans is not None:
            assert abs(len(p) - scans) <= 0.1 * scans, (k, len(p))
    for i in range(len(poses)):
        for j in range(i + 1, len(poses)):
            gap = max(directed_hausdorff(poses[i], poses[j])[0], directed_hausdorff(poses[j], poses[i])[0])
            assert gap > distinct * side, f"robots {i} and {j} drive nearly the same loop ({gap:.0f} px apart)"
    return poses


@needs_real_plan
@pytest.mark.parametrize("scenario", ["low", "high"])
def test_real_plan_paths_are_distinct_and_collision_free(real_plan, real_paths, scenario):
    assert len(real_paths[scenario]) == 7
    check_usable(real_plan, real_paths[scenario], scans=2430)


@needs_real_plan
def test_real_plan_coverage_follows_the_scenario(real_plan, real_paths):
    low = coverage(real_paths["low"], real_plan)
    high = coverage(real_paths["high"], real_plan)
    # together the team sees (nearly) all of the building in both scenarios
    assert low["team"] >= 0.9 and high["team"] >= 0.9, (low["team"], high["team"])
    # low: every robot tours the whole building, so each sees much of it and little is its own
    assert low["robot"].min() >= 0.4 and low["exclusive"].max() <= 0.1, low
    # high: each robot sees its own part: a share near 1/7, most of it seen by no other robot
    assert high["robot"].max() <= 0.3 and high["robot"].max() <= 2.0 * high["robot"].min(), high
    assert high["exclusive"].mean() >= 0.7 and high["exclusive"].min() >= 0.5, high
    overlap_low = path_overlap(real_paths["low"], real_plan.shape)
    overlap_high = path_overlap(real_paths["high"], real_plan.shape)
    assert overlap_low.mean() > 0.7 and overlap_high.mean() < 0.1


def test_coverage_counts_what_a_loop_sees():
    occupancy = np.ones((100, 200))
    occupancy[10:90, 10:95] = 0.0  # two rooms with no door
    occupancy[10:90, 105:190] = 0.0
    shape = occupancy.shape
    square = np.array([[30.0, 30.0], [30.0, 70.0], [70.0, 70.0], [70.0, 30.0], [30.0, 30.0]])  # (row, col)
    left = pixel_to_world_rc(square, shape)
    right = pixel_to_world_rc(square + [0.0, 95.0], shape)
    cov = coverage([left, right], occupancy, sight_range=300.0, cell=1)
    free = (occupancy == 0).sum()
    # each robot sees exactly its room: the wall between them blocks every ray
    np.testing.assert_allclose(cov["robot"], [80 * 85 / free, 80 * 85 / free], rtol=0.02)
    assert cov["team"] == pytest.approx(1.0, abs=0.02)
    np.testing.assert_allclose(cov["exclusive"], 1.0)
    near = coverage([left], occupancy, sight_range=10.0, cell=1)["robot"][0]
    assert near < 0.5 * cov["robot"][0]  # a short sight range sees a band along the loop only
    both = coverage([left, left], occupancy, sight_range=300.0, cell=1)
    np.testing.assert_allclose(both["exclusive"], 0.0)


def pixel_to_world_rc(rc, shape):
    from cocol_dist.data.floorplan import pixel_to_world, world_to_normalized
    return world_to_normalized(pixel_to_world(rc, shape), shape)


@needs_real_plan
def test_any_size_and_aspect_ratio(real_plan):
    # a tall crop of the real building at a third of its resolution, then the same crop lying on its side
    tall = real_plan[::3, : 2 * real_plan.shape[1] // 5 : 3]
    tall = (tall >= 0.5).astype(np.float64)
    for occupancy in (tall, tall.T.copy()):
        for scenario in ("low", "high"):
            loops = generate_trajectories(occupancy, robots=4, scenario=scenario, seed=1)
            check_usable(occupancy, loops, distinct=0.03)
            cov = coverage(loops, occupancy)
            assert cov["team"] >= 0.85, (occupancy.shape, scenario, cov)
