"""Robot trajectories for the mapping experiment (experiment spec §4.3).

* Waypoint files, the paper's format: ``1.npy ... N.npy`` in one directory, one robot each, a (K, 2)
  float array of closed-loop waypoints in normalised coordinates (x_norm, y_norm) in [-1, 1]
  (world = normalised * (nx/2, ny/2)): :func:`load_waypoints`, :func:`save_waypoints`.
* :func:`interpolate`: the paper's cubic ``interp1d`` over the waypoint index, ``points_per_segment``
  poses per waypoint interval; one lidar scan is taken at each pose.
* :func:`generate_trajectories`: the paper's waypoints were placed by hand on a plan we do not have,
  so loops are planned automatically on any plan in two scenarios:

  - ``"low"`` heterogeneity: every robot tours the same global route through the building (a
    travelling-salesman order of all rooms), starting at a different offset, in alternating
    directions, and visiting a random ``visit_fraction`` of the rooms, so paths overlap heavily;
  - ``"high"`` heterogeneity: the global route is cut into ``robots`` contiguous pieces and each
    robot loops through its own piece only, so robots share little beyond corridors.

  Inside a room a robot circles the room (four inset corners) rather than touching one point, so
  every loop is a genuine loop and sees the whole room. Routes are shortest paths on a grid over
  the free space eroded by ``clearance`` (a distance transform), weighted to prefer the middle of
  corridors and doors. After spline interpolation every pose is checked to have density < 0.5 and
  at least ``clearance / 2`` pixels to the nearest wall pixel; waypoints are added where it does
  not (the check is a guarantee, not a hope: failure raises).
* :func:`path_overlap`: per robot, the fraction of its visited grid cells that another robot also
  visits (low > high; tests check it).

Rooms come from ``FloorPlan.rooms`` for generated plans; for a plan loaded from a PNG they are the
watershed regions of the distance transform of the free space.
"""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import networkx as nx
import numpy as np
from scipy import ndimage, sparse
from scipy.interpolate import interp1d
from scipy.sparse import csgraph

from .floorplan import (
    FloorPlan,
    density_function,
    normalized_to_world,
    pixel_to_world,
    world_to_normalized,
    world_to_pixel,
)

__all__ = [
    "SPLINE_RES",
    "SCENARIOS",
    "load_waypoints",
    "save_waypoints",
    "validate_waypoints",
    "interpolate",
    "generate_trajectories",
    "path_overlap",
]

PathLike = Union[str, "os.PathLike[str]"]

#: Poses per waypoint interval (the paper's spline_res).
SPLINE_RES = 30
#: interp1d(kind="cubic") needs at least four points.
MIN_WAYPOINTS = 4
SCENARIOS = ("low", "high")
#: Wall clearance of planned routes: this fraction of the larger image side, at least MIN_CLEARANCE px.
CLEARANCE_FRACTION = 0.01
MIN_CLEARANCE = 3.0
#: Interpolated poses must keep this fraction of the clearance to the nearest wall pixel.
INTERPOLATED_CLEARANCE_FRACTION = 0.5
#: Default waypoint spacing as a fraction of the larger image side. With SPLINE_RES = 30 it gives a
#: pose step of 0.001 * side (paper: about 2 px on its 2167 px plan; 0.54 px at 540 px).
WAYPOINT_SPACING_FRACTION = 0.03
#: Routes are planned on a grid with about this many cells along the larger image side.
PLANNER_CELLS = 180
#: Edge cost factor 1 + WALL_COST * clearance / distance-to-wall: routes keep to the middle.
WALL_COST = 2.0
#: A room's loop passes through its safe corners pulled this fraction of the way to its centre.
ROOM_LOOP_SCALE = 0.5
#: Default fraction of the rooms each robot visits in the "low" scenario.
LOW_VISIT_FRACTION = 0.5
#: Watershed regions of a loaded plan are at least about this fraction of the larger side apart.
REGION_SPACING_FRACTION = 0.08
#: Times waypoints are added where the interpolated path loses clearance before giving up.
MAX_REFINEMENTS = 12
#: Tries at matching scans_per_robot (each lowers the starting waypoint count by the excess).
SCAN_TARGET_ATTEMPTS = 6
#: Grid cell of path_overlap as a fraction of the larger image side.
OVERLAP_CELL_FRACTION = 0.02

_NUMBERED = re.compile(r"^([1-9][0-9]*)\.npy$")


# ----------------------------------------------------------------------------------------------
# Waypoint files


def validate_waypoints(waypoints, name: str = "waypoints") -> np.ndarray:
    """(K, 2) float64 copy; ValueError naming ``name`` unless K >= 4, finite and within [-1, 1]."""
    arr = np.asarray(waypoints)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: waypoints must have shape (K, 2), got {arr.shape}")
    if arr.shape[0] < MIN_WAYPOINTS:
        raise ValueError(f"{name}: {arr.shape[0]} waypoints, need at least {MIN_WAYPOINTS} for a cubic spline")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: waypoints must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: waypoints contain NaN or infinity")
    if np.abs(arr).max() > 1.0:
        raise ValueError(
            f"{name}: waypoints must be normalised coordinates in [-1, 1], found |value| up to "
            f"{np.abs(arr).max():.4g}"
        )
    return arr


def load_waypoints(directory: PathLike, robots: Optional[int] = None) -> List[np.ndarray]:
    """Read ``1.npy ... N.npy`` (N = ``robots``, or every consecutively numbered file) from directory."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"waypoint directory {directory}: no such directory")
    if robots is None:
        numbers = sorted(int(m.group(1)) for f in os.listdir(directory) if (m := _NUMBERED.match(f)))
        if not numbers:
            raise FileNotFoundError(f"waypoint directory {directory}: no 1.npy, 2.npy, ... files")
        robots = len(numbers)
        if numbers != list(range(1, robots + 1)):
            missing = sorted(set(range(1, numbers[-1] + 1)) - set(numbers))
            raise FileNotFoundError(
                f"waypoint directory {directory}: files are not numbered 1..N, missing "
                + ", ".join(f"{k}.npy" for k in missing[:5])
            )
    if robots < 1:
        raise ValueError(f"load_waypoints: robots must be >= 1, got {robots}")
    out = []
    for k in range(1, robots + 1):
        path = directory / f"{k}.npy"
        if not path.is_file():
            raise FileNotFoundError(f"waypoint file {path}: no such file ({robots} robots requested)")
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ValueError(f"waypoint file {path}: not a numeric .npy array ({exc})") from exc
        out.append(validate_waypoints(arr, name=f"waypoint file {path}"))
    return out


def save_waypoints(waypoints: Sequence[np.ndarray], directory: PathLike) -> List[Path]:
    """Write robot k's waypoints to ``directory/{k}.npy`` (k from 1); returns the paths.

    Refuses (FileExistsError) when the directory already holds higher-numbered files, which
    ``load_waypoints(directory)`` would otherwise read as extra robots.
    """
    directory = Path(directory)
    arrays = [validate_waypoints(w, name=f"robot {k + 1}") for k, w in enumerate(waypoints)]
    directory.mkdir(parents=True, exist_ok=True)
    stale = sorted(
        f for f in os.listdir(directory) if (m := _NUMBERED.match(f)) and int(m.group(1)) > len(arrays)
    )
    if stale:
        raise FileExistsError(
            f"waypoint directory {directory}: already holds {', '.join(stale[:5])} beyond the "
            f"{len(arrays)} robots being saved; remove them or use another directory"
        )
    paths = []
    for k, arr in enumerate(arrays, start=1):
        path = directory / f"{k}.npy"
        np.save(path, arr)
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------------
# Interpolation


def interpolate(waypoints, points_per_segment: int = SPLINE_RES) -> np.ndarray:
    """The paper's path: cubic interp1d of x and y over the waypoint index.

    A loop whose last waypoint differs from its first is closed by appending the first. With K
    waypoints (after closing) it returns points_per_segment * (K - 1) poses at equally spaced
    index values from 0 to K - 1 (paper: 82 waypoints -> 2430 poses). Interpolation is linear in
    the coordinates, so normalised and world coordinates give the same path up to scale.
    """
    pts = np.asarray(waypoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"interpolate: waypoints must have shape (K, 2), got {pts.shape}")
    if not np.array_equal(pts[0], pts[-1]):
        pts = np.vstack([pts, pts[:1]])
    if len(pts) < MIN_WAYPOINTS:
        raise ValueError(f"interpolate: {len(pts)} waypoints (closed), need at least {MIN_WAYPOINTS}")
    index = np.arange(len(pts))
    u = np.linspace(0.0, index[-1], points_per_segment * index[-1])
    return interp1d(index, pts, kind="cubic", axis=0)(u)


# ----------------------------------------------------------------------------------------------
# Route planning on the free space


class _Planner:
    """Shortest routes on a coarse 8-connected grid over the free space eroded by ``clearance``."""

    def __init__(self, occupancy: np.ndarray, clearance: float):
        self.shape = occupancy.shape
        self.clearance = clearance
        #: Distance (px) from every pixel to the nearest occupied pixel.
        self.distance = ndimage.distance_transform_edt(occupancy < 0.5)
        self.step = max(1, int(round(max(self.shape) / PLANNER_CELLS)))
        coarse = self.distance[:: self.step, :: self.step]
        safe = coarse >= clearance
        if not safe.any():
            raise ValueError(
                f"generate_trajectories: no free pixel is {clearance:.1f} px from a wall; lower clearance"
            )
        self.grid_shape = coarse.shape
        ids = np.full(coarse.shape, -1)
        ids[safe] = np.arange(int(safe.sum()))
        rows_cols = np.argwhere(safe)
        node_distance = coarse[safe]
        height, width = coarse.shape
        src, dst, cost = [], [], []
        for dr, dc in ((0, 1), (1, 0), (1, 1), (1, -1)):  # each undirected 8-neighbour pair once
            cols_a = slice(0, width - dc) if dc >= 0 else slice(-dc, width)
            cols_b = slice(dc, width) if dc >= 0 else slice(0, width + dc)
            a, b = ids[: height - dr, cols_a], ids[dr:, cols_b]
            both = (a >= 0) & (b >= 0)
            ia, ib = a[both], b[both]
            mean_distance = 0.5 * (node_distance[ia] + node_distance[ib])
            src.append(ia)
            dst.append(ib)
            cost.append(self.step * np.hypot(dr, dc) * (1.0 + WALL_COST * clearance / mean_distance))
        n = len(rows_cols)
        self.graph = sparse.csr_matrix(
            (np.concatenate(cost), (np.concatenate(src), np.concatenate(dst))), shape=(n, n)
        )
        _, component = csgraph.connected_components(self.graph, directed=False)
        main = np.argmax(np.bincount(component))
        #: Nodes of the largest connected part of the safe grid; every route stays in it.
        self.usable = component == main
        self.node_cell = rows_cols  # (n, 2) coarse (i, j)
        self.node_pixel = rows_cols * self.step  # (n, 2) pixel (row, col)
        self.node_distance = node_distance
        self._dist = self._pred = None
        self._row: Dict[int, int] = {}

    def solve(self, sources: Sequence[int]) -> None:
        """Single-source shortest paths from every node in ``sources`` (one csgraph call)."""
        sources = sorted(set(int(s) for s in sources))
        self._dist, self._pred = csgraph.dijkstra(
            self.graph, directed=False, indices=sources, return_predecessors=True
        )
        self._row = {s: k for k, s in enumerate(sources)}

    def distance_between(self, a: int, b: int) -> float:
        return float(self._dist[self._row[a], b])

    def route(self, a: int, b: int) -> List[int]:
        """Node ids of the shortest route a -> b, both included."""
        pred = self._pred[self._row[a]]
        out = [b]
        while out[-1] != a:
            out.append(int(pred[out[-1]]))
            if out[-1] < 0:
                raise RuntimeError(f"no route between planner nodes {a} and {b}")
        return out[::-1]


def _region_labels(plan: FloorPlan, planner: _Planner) -> np.ndarray:
    """Region id (-1: none) of every usable planner node: plan rooms, else watershed regions."""
    labels = np.full(len(planner.node_pixel), -1)
    rows, cols = planner.node_pixel[:, 0], planner.node_pixel[:, 1]
    if plan.rooms:
        for k, (r0, c0, r1, c1) in enumerate(plan.rooms):
            labels[(rows >= r0) & (rows < r1) & (cols >= c0) & (cols < c1)] = k
    else:
        from skimage.feature import peak_local_max
        from skimage.segmentation import watershed

        mask = np.zeros(planner.grid_shape, dtype=bool)
        cells = planner.node_cell[planner.usable]
        mask[cells[:, 0], cells[:, 1]] = True
        coarse_distance = np.where(mask, planner.distance[:: planner.step, :: planner.step], 0.0)
        spacing = max(1, int(round(REGION_SPACING_FRACTION * max(plan.shape) / planner.step)))
        peaks = peak_local_max(coarse_distance, min_distance=spacing, labels=mask.astype(int))
        markers = np.zeros(planner.grid_shape, dtype=int)
        markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
        regions = watershed(-coarse_distance, markers, mask=mask) - 1
        labels = regions[planner.node_cell[:, 0], planner.node_cell[:, 1]]
    labels[~planner.usable] = -1
    return labels


def _room_goals(planner: _Planner, labels: np.ndarray) -> List[List[int]]:
    """Per region (with usable nodes), the planner nodes of its loop: up to four inset corners."""
    goals = []
    for region in range(labels.max() + 1):
        nodes = np.flatnonzero(labels == region)
        if nodes.size == 0:
            continue
        pix = planner.node_pixel[nodes].astype(np.float64)
        centre = pix.mean(axis=0)
        loop: List[int] = []
        for direction in ((-1, -1), (-1, 1), (1, 1), (1, -1)):  # cyclic order around the centre
            extreme = pix[np.argmax((pix - centre) @ np.array(direction))]
            target = centre + ROOM_LOOP_SCALE * (extreme - centre)
            node = int(nodes[np.argmin(np.sum((pix - target) ** 2, axis=1))])
            if node not in loop:
                loop.append(node)
        goals.append(loop)
    return goals


def _tsp_order(planner: _Planner, anchors: List[int]) -> List[int]:
    """Indices into anchors in a short tour order (Christofides on route lengths)."""
    n = len(anchors)
    if n <= 3:
        return list(range(n))
    graph = nx.Graph()
    for i in range(n):
        for j in range(i + 1, n):
            graph.add_edge(i, j, weight=planner.distance_between(anchors[i], anchors[j]))
    cycle = nx.approximation.christofides(graph, weight="weight")[:-1]
    # Start after the longest leg (usually the walk back along the corridors), so that contiguous
    # pieces of the order are contiguous in space.
    legs = [graph[a][b]["weight"] for a, b in zip(cycle, cycle[1:] + cycle[:1])]
    start = (int(np.argmax(legs)) + 1) % n
    return cycle[start:] + cycle[:start]


def _assign_regions(
    order: List[int], robots: int, scenario: str, visit_fraction: float, rng: np.random.Generator
) -> List[List[int]]:
    """Per robot, the regions it visits, in visiting order."""
    n = len(order)
    if scenario == "high":
        if n >= robots:
            bounds = np.round(np.linspace(0, n, robots + 1)).astype(int)
            return [order[bounds[i]: bounds[i + 1]] for i in range(robots)]
        return [[order[(i * n) // robots]] for i in range(robots)]
    plans = []
    for i in range(robots):
        offset = (i * n) // robots
        rotated = order[offset:] + order[:offset]
        keep = rng.random(n) < visit_fraction
        if keep.sum() < min(2, n):
            keep[rng.choice(n, size=min(2, n), replace=False)] = True
        plans.append([r for r, k in zip(rotated, keep) if k])
    for region in order:  # every room is mapped by someone
        if not any(region in p for p in plans):
            i = int(np.argmin([len(p) for p in plans]))
            offset = (i * n) // robots
            rotated = order[offset:] + order[:offset]
            visit = set(plans[i]) | {region}
            plans[i] = [r for r in rotated if r in visit]
    return plans


def _loop_nodes(planner: _Planner, goals: List[List[int]], regions: List[int]) -> List[int]:
    """Closed route through the regions' loops: enter each at the corner nearest the previous goal."""
    sequence: List[int] = []
    for region in regions:
        loop = goals[region]
        if sequence:
            start = int(np.argmin([planner.distance_between(sequence[-1], g) for g in loop]))
            loop = loop[start:] + loop[:start]
        sequence += loop
    sequence = [g for k, g in enumerate(sequence) if k == 0 or g != sequence[k - 1]]
    if len(sequence) > 1 and sequence[-1] == sequence[0]:
        sequence.pop()
    nodes = [sequence[0]]
    for a, b in zip(sequence, sequence[1:] + sequence[:1]):
        nodes += planner.route(a, b)[1:]
    return nodes


def _waypoints_from_route(
    route_xy: np.ndarray,
    intervals,
    points_per_segment: int,
    is_safe,
) -> np.ndarray:
    """Closed world-coordinate waypoints, ``intervals(route length)`` equal arc-length intervals
    to start with, refined until every interpolated pose passes ``is_safe``."""
    seg = np.hypot(*np.diff(route_xy, axis=0).T)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    length = arc[-1]
    if length <= 0:
        raise RuntimeError("generate_trajectories: a robot's loop has zero length")
    params = np.linspace(0.0, length, max(MIN_WAYPOINTS, int(intervals(length))) + 1)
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
        params = np.unique(np.concatenate([params, 0.5 * (params[segments] + params[segments + 1])]))
    raise RuntimeError(
        f"generate_trajectories: interpolated loop still leaves the clearance margin after "
        f"{MAX_REFINEMENTS} refinements"
    )


def _waypoints_for_scans(route_xy, scans: int, points_per_segment: int, is_safe) -> np.ndarray:
    """Waypoints whose interpolation has close to ``scans`` poses: the refinement adds waypoints at
    tight corners, so start from fewer and keep the attempt closest to the target."""
    target = max(MIN_WAYPOINTS, int(round(scans / points_per_segment)))
    start, best = target, None
    for _ in range(SCAN_TARGET_ATTEMPTS):
        points = _waypoints_from_route(route_xy, lambda length: start, points_per_segment, is_safe)
        excess = len(points) - 1 - target
        if best is None or abs(excess) < abs(len(best) - 1 - target):
            best = points
        if excess <= 0 or start <= MIN_WAYPOINTS:
            break
        start = max(MIN_WAYPOINTS, start - excess)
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
    """Closed-loop waypoints (K, 2), normalised to [-1, 1], for each robot (see the module docstring).

    ``clearance`` (px, default 1% of the larger side, at least 3) is the wall distance routes are
    planned with; interpolated poses keep at least half of it and have density < 0.5.
    ``waypoint_spacing`` (world px, default 3% of the larger side) sets K, hence the number of scans
    ``points_per_segment * (K - 1)``; waypoints are added near tight corners. ``scans_per_robot``
    instead chooses K per robot so that each robot gets close to that many scans (the paper: 2430;
    typically within a few percent), at the cost of a pose step that depends on the loop length. ``seed`` drives the
    "low" scenario's room subsets; the "high" scenario is determined by the plan. Every room with
    a free spot ``clearance`` from the walls, reachable from the main free space, is visited by at
    least one robot in either scenario.
    """
    if scenario not in SCENARIOS:
        raise ValueError(f"generate_trajectories: scenario must be one of {SCENARIOS}, got {scenario!r}")
    if robots < 1:
        raise ValueError(f"generate_trajectories: robots must be >= 1, got {robots}")
    if not 0.0 < visit_fraction <= 1.0:
        raise ValueError(f"generate_trajectories: visit_fraction must be in (0, 1], got {visit_fraction}")
    if not isinstance(plan, FloorPlan):
        plan = FloorPlan(np.asarray(plan, dtype=np.float64))
    shape = plan.shape
    side = max(shape)
    clearance = max(MIN_CLEARANCE, CLEARANCE_FRACTION * side) if clearance is None else float(clearance)
    spacing = WAYPOINT_SPACING_FRACTION * side if waypoint_spacing is None else float(waypoint_spacing)
    rng = np.random.default_rng(seed)

    planner = _Planner(plan.occupancy, clearance)
    labels = _region_labels(plan, planner)
    goals = _room_goals(planner, labels)
    if not goals:
        raise ValueError("generate_trajectories: the plan has no room reachable with this clearance")
    anchors = [loop[0] for loop in goals]
    planner.solve([g for loop in goals for g in loop])
    order = _tsp_order(planner, anchors)
    assignment = _assign_regions(order, robots, scenario, visit_fraction, rng)
    for i, regions in enumerate(assignment):  # a loop needs two distinct goals
        while len({g for r in regions for g in goals[r]}) < 2 and len(regions) < len(order):
            nxt = order[(order.index(regions[-1]) + 1) % len(order)]
            regions.append(nxt)
        if len({g for r in regions for g in goals[r]}) < 2:
            raise ValueError("generate_trajectories: the plan's free space is too small for a loop")

    initial = lambda length: int(np.ceil(length / spacing))  # noqa: E731
    density = density_function(plan.occupancy)
    margin = INTERPOLATED_CLEARANCE_FRACTION * clearance

    def is_safe(poses: np.ndarray) -> np.ndarray:
        rc = world_to_pixel(poses, shape)
        wall_distance = ndimage.map_coordinates(planner.distance, rc.T, order=1, mode="nearest")
        return (density.at(poses) < 0.5) & (wall_distance >= margin)

    out = []
    for i, regions in enumerate(assignment):
        nodes = _loop_nodes(planner, goals, regions)
        route = pixel_to_world(planner.node_pixel[nodes], shape)
        if scenario == "low" and i % 2 == 1:
            route = route[::-1]
        if scans_per_robot is None:
            waypoints = _waypoints_from_route(route, initial, points_per_segment, is_safe)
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
