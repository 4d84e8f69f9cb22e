"""Robot trajectories for the mapping experiment (experiment spec §4.3).

* Waypoint files, the paper's format: ``1.npy ... N.npy`` in one directory, one robot each, a (K, 2)
  float array of closed-loop waypoints in normalised coordinates (x_norm, y_norm) in [-1, 1]
  (world = normalised * (nx/2, ny/2)): :func:`load_waypoints`, :func:`save_waypoints`.
* :func:`interpolate`: the paper's cubic ``interp1d`` over the waypoint index, ``points_per_segment``
  poses per waypoint interval; one lidar scan is taken at each pose.
* :func:`generate_trajectories`: loops planned automatically on any plan (any size and aspect
  ratio), one distinct loop per robot, in two scenarios:

  - ``"low"`` heterogeneity: viewpoints spread over the whole building (k-means centres of every
    region's free space, one per (7% of the larger side)² of area); each viewpoint is one robot's
    own, and each robot also visits a random ``visit_fraction`` of the others; its loop is a short
    tour (Christofides, networkx) through its viewpoints, started near its part of the building (so
    robots start spread out) and driven in alternating directions. Every robot crosses the whole
    building; routes overlap heavily yet differ.
  - ``"high"`` heterogeneity: the free space is split into ``robots`` connected parts of about
    equal area (a balanced geodesic Voronoi partition: csgraph Dijkstra from the parts' seeds with
    additive offsets); each robot tours finer viewpoints (every (6% of the side)²) of its own part
    only, on a graph where leaving the part costs OUTSIDE_COST times more.

  Routes are shortest paths on a grid over the free space eroded by ``clearance`` (a distance
  transform), weighted to prefer the middle of corridors and doors, with every stretch that a
  straight segment can replace replaced by it. After spline interpolation every pose is checked to
  have density < 0.5, at least ``clearance / 2`` pixels to the nearest wall pixel and less than
  ``clearance`` to the next pose (so no wall lies between two scans); waypoints are added where it
  does not (the check is a guarantee, not a hope: failure raises).
* :func:`path_overlap`: per robot, the fraction of its visited grid cells that another robot also
  visits (low > high; tests check it).
* :func:`coverage`: the fraction of the free space each robot sees from its loop (line of sight
  within a sight range), the team's union, and the share of each robot's view no one else has.

Regions ("rooms") come from ``FloorPlan.rooms`` for generated plans (corridors: watershed regions);
for a plan loaded from a PNG they are the watershed regions of the distance transform of the free
space (scikit-image).
"""

from __future__ import annotations

from typing import List, Optional, Sequence, TypedDict, Union

import numpy as np
from scipy import ndimage

from .floorplan import (
    FloorPlan,
    add_border,
    default_border,
    density_function,
    normalized_to_world,
    pixel_to_world,
    world_to_normalized,
    world_to_pixel,
)
from .route_planning import _confined_graph, _loop_route, _partition, _Planner, _region_labels, _viewpoints
from .waypoints import (MIN_WAYPOINTS, SPLINE_RES, interpolate, load_waypoints, save_waypoints,
                        validate_waypoints)

__all__ = [
    "SPLINE_RES",
    "SCENARIOS",
    "load_waypoints",
    "save_waypoints",
    "validate_waypoints",
    "interpolate",
    "generate_trajectories",
    "path_overlap",
    "coverage",
]

SCENARIOS = ("low", "high")
#: Wall clearance of planned routes: this fraction of the larger image side, at least MIN_CLEARANCE px.
CLEARANCE_FRACTION = 0.01
MIN_CLEARANCE = 3.0
#: Interpolated poses must keep this fraction of the clearance to the nearest wall pixel.
INTERPOLATED_CLEARANCE_FRACTION = 0.5
#: Default waypoint spacing as a fraction of the larger image side. With SPLINE_RES = 30 it gives a
#: pose step of 0.001 * side (paper: about 2 px on its 2167 px plan; 0.54 px at 540 px).
WAYPOINT_SPACING_FRACTION = 0.03
#: Default share of the building's viewpoints each robot visits in the "low" scenario (besides its own).
LOW_VISIT_FRACTION = 0.25
#: Viewpoint squares as a fraction of the larger side: "low" tours the building through coarse
#: viewpoints, "high" covers each robot's part through finer ones.
LOW_VIEWPOINT_FRACTION = 0.07
HIGH_VIEWPOINT_FRACTION = 0.06
#: Times waypoints are added where the interpolated path loses clearance before giving up.
MAX_REFINEMENTS = 12
#: Tries at matching scans_per_robot (a bisection over the starting waypoint count).
SCAN_TARGET_ATTEMPTS = 8
#: Grid cell of path_overlap as a fraction of the larger image side.
OVERLAP_CELL_FRACTION = 0.02
#: coverage(): sight range as a fraction of the larger side (a quarter of the default lidar beam,
#: where neighbouring beams of the paper's 20 are still 1.6% of the side apart), rays per sample,
#: and grid squares along the larger side.
COVERAGE_RANGE_FRACTION = 0.05
COVERAGE_RAYS = 72
COVERAGE_CELLS = 400
#: coverage(): the path is sampled every this fraction of the sight range.
COVERAGE_SAMPLE_FRACTION = 0.25


def _waypoints_from_route(
    route_xy: np.ndarray,
    intervals,
    points_per_segment: int,
    is_safe,
) -> np.ndarray:
    """Closed world-coordinate waypoints along the polyline ``route_xy``, refined until every
    interpolated pose passes ``is_safe``. To start with: every vertex, and each edge split evenly
    into pieces no longer than length / ``intervals(route length)``."""
    seg = np.hypot(*np.diff(route_xy, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    length = arc[-1]
    if length <= 0:
        raise RuntimeError("generate_trajectories: a robot's loop has zero length")
    piece = length / max(MIN_WAYPOINTS, int(intervals(length)))
    params = np.unique(np.concatenate(
        [np.linspace(a, b, int(np.ceil((b - a) / piece - 1e-9)) + 1) for a, b in zip(arc[:-1], arc[1:]) if b > a]
    ))
    for _ in range(MAX_REFINEMENTS + 1):
        points = np.stack([np.interp(params, arc, route_xy[:, 0]), np.interp(params, arc, route_xy[:, 1])], axis=1)
        points[-1] = points[0]
        poses = interpolate(points, points_per_segment)
        bad = ~is_safe(poses)
        if not bad.any():
            return points
        k = len(points)
        u = np.linspace(0.0, k - 1, points_per_segment * (k - 1))[bad]
        segments = np.unique(np.minimum(np.floor(u).astype(int), k - 2))
        # split the bad intervals and their neighbours, so that neighbouring intervals never differ by
        # more than a factor of two (uneven spacing makes the index-parameterised spline overshoot)
        segments = np.unique(np.clip(np.concatenate([segments - 1, segments, segments + 1]), 0, k - 2))
        params = np.unique(np.concatenate([params, 0.5 * (params[segments] + params[segments + 1])]))
    raise RuntimeError(
        f"generate_trajectories: interpolated loop still leaves the clearance margin after "
        f"{MAX_REFINEMENTS} refinements"
    )


def _waypoints_for_scans(route_xy, scans: int, points_per_segment: int, is_safe) -> np.ndarray:
    """Waypoints whose interpolation has close to ``scans`` poses. The refinement adds waypoints at
    tight corners, so the starting count is found by bisection (the final count grows with it) and
    the attempt closest to the target is kept."""
    target = max(MIN_WAYPOINTS, int(round(scans / points_per_segment)))
    low, high, best = MIN_WAYPOINTS, target, None
    for _ in range(SCAN_TARGET_ATTEMPTS):
        start = (low + high) // 2 if best is not None else target
        points = _waypoints_from_route(route_xy, lambda length: start, points_per_segment, is_safe)
        excess = len(points) - 1 - target
        if best is None or abs(excess) < abs(len(best) - 1 - target):
            best = points
        if excess == 0 or high - low <= 1:
            break
        if excess > 0:
            high = start
        else:
            low = start
    assert best is not None  # set by the first attempt
    return best


def generate_trajectories(
    plan: Union[FloorPlan, np.ndarray],
    robots: int = 7,
    scenario: str = "low",
    seed: int = 0,
    *,
    clearance: Optional[float] = None,
    waypoint_spacing: Optional[float] = None,
    points_per_segment: int = SPLINE_RES,
    visit_fraction: float = LOW_VISIT_FRACTION,
    scans_per_robot: Optional[int] = None,
) -> List[np.ndarray]:
    """Closed-loop waypoints (K, 2), normalised to [-1, 1], one distinct loop per robot (see the module
    docstring for the two scenarios).

    ``clearance`` (px, default 1% of the larger side, at least 3) is the wall distance routes are
    planned with; interpolated poses keep at least half of it and have density < 0.5.
    ``waypoint_spacing`` (world px, default 3% of the larger side) sets K, hence the number of scans
    ``points_per_segment * (K - 1)``; waypoints are added near tight corners. ``scans_per_robot``
    instead chooses K per robot so that each robot gets close to that many scans (the paper: 2430;
    typically within a few percent), at the cost of a pose step that depends on the loop length.
    ``visit_fraction`` is the share of the building's viewpoints each robot visits in the "low"
    scenario beyond its own. ``seed`` drives the partition's first seed and the "low" subsets; the
    result is deterministic per (plan, arguments).
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"generate_trajectories: scenario must be one of {SCENARIOS}, got {scenario!r}")
    if robots < 1:
        raise ValueError(f"generate_trajectories: robots must be >= 1, got {robots}")
    if not 0.0 <= visit_fraction <= 1.0:
        raise ValueError(f"generate_trajectories: visit_fraction must be in [0, 1], got {visit_fraction}")
    if not isinstance(plan, FloorPlan):
        plan = FloorPlan(np.asarray(plan, dtype=np.float64))
    shape = plan.shape
    side = max(shape)
    clearance = max(MIN_CLEARANCE, CLEARANCE_FRACTION * side) if clearance is None else float(clearance)
    spacing = WAYPOINT_SPACING_FRACTION * side if waypoint_spacing is None else float(waypoint_spacing)
    rng = np.random.default_rng(seed)

    # plan on the occupancy with the paper's border (scaled), which the mapping task adds to a loaded
    # plan: paths made for a plan without one stay usable with it
    planner = _Planner(add_border(plan.occupancy, default_border(shape)), clearance)
    labels = _region_labels(plan, planner)
    cells = _partition(planner, robots, rng)
    usable = np.flatnonzero(planner.usable)
    routes: List[np.ndarray] = []
    if scenario == "low":
        points = _viewpoints(planner, usable, labels, LOW_VIEWPOINT_FRACTION * side, rng)
        if len(points) < 2:
            raise ValueError("generate_trajectories: the plan's free space is too small for a loop")
        own = rng.permutation(len(points))  # every viewpoint is some robot's own: the team sees it all
        for i in range(robots):
            visit = rng.random(len(points)) < visit_fraction
            visit[own[i::robots]] = True
            if visit.sum() < 2:
                visit[rng.choice(np.flatnonzero(~visit), 2 - int(visit.sum()), replace=False)] = True
            centre = planner.node_pixel[cells == i].mean(axis=0)  # robots start spread out
            route = _loop_route(planner, points[visit], planner.graph, start_near=centre)
            routes.append(route[::-1] if i % 2 else route)
    else:
        for i in range(robots):
            members = np.flatnonzero(cells == i)
            points = _viewpoints(planner, members, labels, HIGH_VIEWPOINT_FRACTION * side, rng)
            if len(points) < 2:  # a tiny cell: its two mutually farthest nodes
                if len(members) < 2:
                    raise ValueError(f"generate_trajectories: the free space is too small for {robots} robots")
                pix = planner.node_pixel[members]
                far = members[np.argmax(np.sum((pix - pix[0]) ** 2, axis=1))]
                points = np.array([members[np.argmax(np.sum((pix - planner.node_pixel[far]) ** 2, axis=1))], far])
            routes.append(_loop_route(planner, points, _confined_graph(planner, cells == i)))

    density = density_function(plan.occupancy)
    margin = INTERPOLATED_CLEARANCE_FRACTION * clearance

    def is_safe(poses: np.ndarray) -> np.ndarray:
        """Free, ``margin`` from every wall pixel, and closer than 2 * margin to the next pose, so
        the straight line between two consecutive scans stays clear of walls too."""
        rc = world_to_pixel(poses, shape)
        wall_distance = ndimage.map_coordinates(planner.distance, rc.T, order=1, mode="nearest")
        step = np.hypot(*(np.roll(poses, -1, axis=0) - poses).T)
        return (density.at(poses) < 0.5) & (wall_distance >= margin) & (step < 2.0 * margin)

    out = []
    for vertices in routes:
        route = pixel_to_world(vertices, shape)
        if scans_per_robot is None:
            waypoints = _waypoints_from_route(route, lambda length: int(np.ceil(length / spacing)),
                                              points_per_segment, is_safe)
        else:
            waypoints = _waypoints_for_scans(route, scans_per_robot, points_per_segment, is_safe)
        out.append(world_to_normalized(waypoints, shape))
    return out


# ----------------------------------------------------------------------------------------------
# Overlap metric


def path_overlap(paths: Sequence[np.ndarray], shape: Sequence[int], cell_size: Optional[float] = None) -> np.ndarray:
    """Per robot, the fraction of the grid cells its path visits that another robot's path visits.

    ``paths`` are normalised (K, 2) arrays (waypoints or interpolated poses), read as closed
    polylines; cells are ``cell_size`` pixels (default 2% of the larger side). Returns (N,) in
    [0, 1]; its mean is the team's overlap.
    """
    cell = OVERLAP_CELL_FRACTION * max(shape) if cell_size is None else float(cell_size)
    grid_cols = int(np.ceil(shape[1] / cell)) + 1
    visited = []
    for path in paths:
        rc = world_to_pixel(normalized_to_world(np.asarray(path, dtype=np.float64), shape), shape)
        rc = np.vstack([rc, rc[:1]])
        seg = np.hypot(*np.diff(rc, axis=0).T)
        arc = np.concatenate([[0.0], np.cumsum(seg)])
        s = np.linspace(0.0, arc[-1], max(2, int(np.ceil(arc[-1] / (cell / 4))) + 1))
        dense = np.stack([np.interp(s, arc, rc[:, 0]), np.interp(s, arc, rc[:, 1])], axis=1)
        ij = np.floor(dense / cell).astype(int)
        visited.append(np.unique(ij[:, 0] * grid_cols + ij[:, 1]))
    all_cells, multiplicity = np.unique(np.concatenate(visited), return_counts=True)
    shared = all_cells[multiplicity >= 2]
    return np.array([np.isin(cells, shared).mean() for cells in visited])


# ----------------------------------------------------------------------------------------------
# Coverage metric


class Coverage(TypedDict):
    """What :func:`coverage` returns (fractions in [0, 1])."""

    robot: np.ndarray
    team: float
    exclusive: np.ndarray


def coverage(
    paths: Sequence[np.ndarray],
    occupancy,
    sight_range: Optional[float] = None,
    rays: int = COVERAGE_RAYS,
    cell: Optional[int] = None,
) -> Coverage:
    """How much of the free space each robot sees from its path, and the team together.

    ``paths`` are normalised (K, 2) arrays (waypoints or interpolated poses), read as closed
    polylines and sampled every COVERAGE_SAMPLE_FRACTION of the sight range. From each sample, ``rays`` rays
    run up to ``sight_range`` pixels (default COVERAGE_RANGE_FRACTION of the larger side) or to the first
    wall; the polygon they span (filled with PIL's ``ImageDraw.polygon``) is what the robot sees there. The
    free space is counted on a grid of ``cell``-pixel squares (default: about 400 along the larger side); a
    square holding any wall pixel is a wall. Returns
    ``robot`` (N,): the fraction of the free space robot i sees;
    ``team``: the fraction some robot sees;
    ``exclusive`` (N,): the fraction of what robot i sees that no other robot sees.
    """
    from PIL import Image, ImageDraw
    from skimage.measure import block_reduce

    occ = np.asarray(occupancy.occupancy if isinstance(occupancy, FloorPlan) else occupancy)
    shape = occ.shape
    cell = max(1, int(round(max(shape) / COVERAGE_CELLS))) if cell is None else int(cell)
    sight = COVERAGE_RANGE_FRACTION * max(shape) if sight_range is None else float(sight_range)
    wall = block_reduce(occ >= 0.5, (cell, cell), np.max, cval=True)
    free = ~wall
    angles = np.linspace(-np.pi, np.pi, rays, endpoint=False)
    directions = np.stack([np.sin(angles), np.cos(angles)], axis=1)  # (row, col) per unit length
    t = np.arange(0.0, sight / cell + 1e-9, 0.5)  # half-cell steps along a ray, in cells
    every = max(1.0, COVERAGE_SAMPLE_FRACTION * sight / cell)  # path samples, in cells
    seen = []
    for path in paths:
        rc = world_to_pixel(normalized_to_world(np.asarray(path, dtype=np.float64), shape), shape) / cell
        rc = np.vstack([rc, rc[:1]])
        arc = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(rc, axis=0).T))])
        s = np.arange(0.0, arc[-1] + 1e-9, every)
        samples = np.stack([np.interp(s, arc, rc[:, 0]), np.interp(s, arc, rc[:, 1])], axis=1)
        points = samples[:, None, None, :] + t[None, None, :, None] * directions[None, :, None, :]
        r = np.clip(np.rint(points[..., 0]).astype(int), 0, wall.shape[0] - 1)
        c = np.clip(np.rint(points[..., 1]).astype(int), 0, wall.shape[1] - 1)
        blocked = wall[r, c]  # (samples, rays, steps)
        reach = np.where(blocked.any(axis=2), np.argmax(blocked, axis=2), len(t) - 1)
        ends = points[np.arange(len(samples))[:, None], np.arange(rays)[None, :], reach]  # (samples, rays, 2)
        canvas = Image.new("1", (wall.shape[1], wall.shape[0]))
        draw = ImageDraw.Draw(canvas)
        for outline in ends:
            draw.polygon([(float(c), float(r)) for r, c in outline], fill=1, outline=1)
        seen.append(np.asarray(canvas, dtype=bool) & free)
    count = np.sum(seen, axis=0)
    total = max(int(free.sum()), 1)
    return {
        "robot": np.array([m.sum() / total for m in seen]),
        "team": float((count > 0).sum() / total),
        "exclusive": np.array([(m & (count == 1)).sum() / max(int(m.sum()), 1) for m in seen]),
    }
