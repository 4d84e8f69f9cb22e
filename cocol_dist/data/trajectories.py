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

import os
import re
from pathlib import Path
from typing import Dict, Iterable, List, Optional, Sequence, TypedDict, Union

import networkx as nx
import numpy as np
from scipy import ndimage, sparse
from scipy.interpolate import interp1d
from scipy.sparse import csgraph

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
#: Default share of the building's viewpoints each robot visits in the "low" scenario (besides its own).
LOW_VISIT_FRACTION = 0.25
#: Viewpoint squares as a fraction of the larger side: "low" tours the building through coarse
#: viewpoints, "high" covers each robot's part through finer ones.
LOW_VIEWPOINT_FRACTION = 0.07
HIGH_VIEWPOINT_FRACTION = 0.06
#: Rounds of the balanced partition (seeds to cell centroids, offsets against excess area).
PARTITION_ITERATIONS = 30
#: Offset growth per round, in cell radii per unit of relative excess area.
PARTITION_GAIN = 0.3
#: In the "high" scenario a route's edges outside the robot's own part cost this many times more.
OUTSIDE_COST = 20.0
#: Watershed regions of a loaded plan are at least about this fraction of the larger side apart.
REGION_SPACING_FRACTION = 0.08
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
        self._dist = self._pred = np.empty((0, 0))  # set by solve()
        self._row: Dict[int, int] = {}

    def solve(self, sources: Iterable[int], graph=None) -> None:
        """Single-source shortest paths from every node in ``sources`` (one csgraph call) on the
        planner graph, or on ``graph`` (the same nodes, other edge costs)."""
        sources = sorted(set(int(s) for s in sources))
        self._dist, self._pred = csgraph.dijkstra(
            self.graph if graph is None else graph, directed=False, indices=sources, return_predecessors=True
        )
        self._row = {s: k for k, s in enumerate(sources)}

    def distance_between(self, a: int, b: int) -> float:
        return float(self._dist[self._row[a], b])

    def clear_segments(self, starts: np.ndarray, ends: np.ndarray) -> np.ndarray:
        """(S,) whether each straight segment between pixel (row, col) points keeps ``clearance``."""
        length = np.hypot(*(ends - starts).T)
        samples = int(np.ceil(length.max())) + 1 if len(length) else 1
        t = np.linspace(0.0, 1.0, max(2, samples))
        points = starts[:, None, :] + t[None, :, None] * (ends - starts)[:, None, :]
        distance = ndimage.map_coordinates(self.distance, points.reshape(-1, 2).T, order=1, mode="nearest")
        return distance.reshape(len(starts), -1).min(axis=1) >= self.clearance

    def shortcut(self, nodes: Sequence[int]) -> np.ndarray:
        """Pixel vertices of the route through ``nodes`` with every stretch that a straight segment
        can replace (keeping the clearance) replaced by it: greedy, longest safe jump first."""
        pix = self.node_pixel[np.asarray(nodes)].astype(np.float64)
        keep, i, n = [0], 0, len(pix)
        while i < n - 1:
            ahead = np.arange(i + 1, n)
            safe = self.clear_segments(np.repeat(pix[i:i + 1], len(ahead), axis=0), pix[ahead])
            safe[0] = True  # neighbouring grid nodes are always joined
            i = int(ahead[np.flatnonzero(safe)[-1]])
            keep.append(i)
        return pix[keep]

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
        unlabelled = planner.usable & (labels < 0)  # corridors and doors: regions of their own
        labels[unlabelled] = len(plan.rooms) + _watershed(plan, planner, unlabelled)[unlabelled]
    else:
        labels = _watershed(plan, planner, planner.usable)
    labels[~planner.usable] = -1
    return labels


def _watershed(plan: FloorPlan, planner: _Planner, nodes: np.ndarray) -> np.ndarray:
    """Watershed regions (ids from 0) of the distance transform over the planner nodes in ``nodes``."""
    from skimage.feature import peak_local_max
    from skimage.segmentation import watershed

    mask = np.zeros(planner.grid_shape, dtype=bool)
    cells = planner.node_cell[nodes]
    mask[cells[:, 0], cells[:, 1]] = True
    coarse_distance = np.where(mask, planner.distance[:: planner.step, :: planner.step], 0.0)
    spacing = max(1, int(round(REGION_SPACING_FRACTION * max(plan.shape) / planner.step)))
    peaks = peak_local_max(coarse_distance, min_distance=spacing, labels=mask.astype(int))
    markers = np.zeros(planner.grid_shape, dtype=int)
    markers[tuple(peaks.T)] = np.arange(1, len(peaks) + 1)
    regions = watershed(-coarse_distance, markers, mask=mask) - 1
    return regions[planner.node_cell[:, 0], planner.node_cell[:, 1]]


def _voronoi(planner: _Planner, seeds: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Index into ``seeds`` of every planner node's nearest seed by route length plus the seed's offset
    (an additively weighted geodesic Voronoi partition; -1 where unreachable). Each cell is connected:
    a node's shortest route from its seed runs through nodes of the same cell."""
    n, k = planner.graph.shape[0], len(seeds)
    virtual = sparse.csr_matrix(
        (np.maximum(offsets, 0.0) + 1e-6, (np.arange(k), np.asarray(seeds) + k)), shape=(k + n, k + n)
    )
    graph = sparse.block_diag([sparse.csr_matrix((k, k)), planner.graph], format="csr") + virtual
    _, _, sources = csgraph.dijkstra(
        graph, directed=False, indices=np.arange(k), return_predecessors=True, min_only=True
    )
    return np.where(sources[k:] >= 0, sources[k:], -1)


def _partition(planner: _Planner, robots: int, rng: np.random.Generator) -> np.ndarray:
    """Cell (0 .. robots-1) of every usable planner node: ``robots`` connected parts of the free space
    of about equal area, compact in route length (-1 off the usable free space).

    Seeds start far apart (farthest-point sampling in route length from a random node); then, in
    PARTITION_ITERATIONS rounds, each seed moves to its cell's node nearest the cell's centroid and
    the additive offset of each seed grows with its cell's excess area, which balances the areas.
    """
    usable = np.flatnonzero(planner.usable)
    if len(usable) < robots:
        raise ValueError(f"generate_trajectories: the free space is too small for {robots} robots")
    chosen = [int(rng.choice(usable))]
    nearest = csgraph.dijkstra(planner.graph, directed=False, indices=chosen[0])
    for _ in range(1, robots):
        chosen.append(int(usable[np.argmax(nearest[usable])]))
        nearest = np.minimum(nearest, csgraph.dijkstra(planner.graph, directed=False, indices=chosen[-1]))
    seeds = np.array(chosen)
    target = len(usable) / robots
    scale = planner.step * np.sqrt(target)  # a cell's radius, in route length
    offsets = np.zeros(robots)
    best, best_spread = None, np.inf
    for _ in range(PARTITION_ITERATIONS):
        cell = _voronoi(planner, seeds, offsets)
        sizes = np.bincount(cell[usable][cell[usable] >= 0], minlength=robots)
        spread = sizes.max() / max(sizes.min(), 1)
        if spread < best_spread:
            best, best_spread = cell, spread
        pix = planner.node_pixel.astype(np.float64)
        for i in range(robots):
            members = np.flatnonzero(cell == i)
            if members.size:
                centre = pix[members].mean(axis=0)
                seeds[i] = members[np.argmin(np.sum((pix[members] - centre) ** 2, axis=1))]
        offsets += PARTITION_GAIN * scale * (sizes / target - 1.0)
        offsets -= offsets.min()
    assert best is not None  # the first iteration's spread is finite
    best = best.copy()
    best[~planner.usable] = -1
    return best


def _viewpoints(
    planner: _Planner, nodes: np.ndarray, labels: np.ndarray, spacing: float, rng: np.random.Generator
) -> np.ndarray:
    """Planner nodes a loop must pass to see all of ``nodes``: in every region that ``nodes`` meet,
    k-means centres (scipy ``kmeans2``) of its nodes, one per ``spacing``² pixels of area (at least
    one), each moved to the region's node nearest it."""
    from scipy.cluster.vq import kmeans2

    out = []
    for region in np.unique(labels[nodes]):
        members = nodes[labels[nodes] == region]
        pix = planner.node_pixel[members].astype(np.float64)
        k = int(min(len(members), max(1, round(len(members) * planner.step ** 2 / spacing ** 2))))
        if k == 1:
            centres = pix.mean(axis=0, keepdims=True)
        else:
            try:
                centres, _ = kmeans2(pix, k, minit="++", rng=rng)
            except TypeError:  # scipy < 1.15
                centres, _ = kmeans2(pix, k, minit="++", seed=rng)
        nearest = np.argmin(((pix[None, :, :] - centres[:, None, :]) ** 2).sum(axis=2), axis=1)
        out.extend(members[np.unique(nearest)])
    return np.array(sorted(set(int(v) for v in out)))


def _tour(distance: np.ndarray) -> List[int]:
    """Short closed tour (Christofides) through points with the symmetric route-length matrix."""
    n = len(distance)
    if n <= 3:
        return list(range(n))
    graph = nx.Graph()
    graph.add_weighted_edges_from((i, j, distance[i, j]) for i in range(n) for j in range(i + 1, n))
    return nx.approximation.christofides(graph, weight="weight")[:-1]


def _loop_route(planner: _Planner, points: np.ndarray, graph, start_near: Optional[np.ndarray] = None) -> np.ndarray:
    """Pixel (row, col) vertices of a closed route through ``points``: a short tour on ``graph``,
    starting at the point nearest ``start_near`` (pixel (row, col)) if given, each leg the shortest
    route with its straight stretches shortcut (viewpoints stay vertices)."""
    points = np.asarray(points)
    if len(points) < 2:
        raise ValueError("generate_trajectories: a loop needs at least two distinct points")
    planner.solve(points, graph)
    distance = np.stack([[planner.distance_between(a, b) for b in points] for a in points])
    order = _tour(distance)
    tour = [int(points[k]) for k in order]
    if start_near is not None:
        start = int(np.argmin(np.sum((planner.node_pixel[tour] - start_near) ** 2, axis=1)))
        tour = tour[start:] + tour[:start]
    vertices = [planner.node_pixel[tour[0]].astype(np.float64)[None, :]]
    for a, b in zip(tour, tour[1:] + tour[:1]):
        vertices.append(planner.shortcut(planner.route(a, b))[1:])
    return np.concatenate(vertices)


def _confined_graph(planner: _Planner, inside: np.ndarray):
    """The planner graph with edges that leave ``inside`` (a node mask) OUTSIDE_COST times as long."""
    coo = planner.graph.tocoo()
    factor = np.where(inside[coo.row] & inside[coo.col], 1.0, OUTSIDE_COST)
    return sparse.csr_matrix((coo.data * factor, (coo.row, coo.col)), shape=planner.graph.shape)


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
