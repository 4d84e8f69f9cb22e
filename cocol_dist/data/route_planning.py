"""Route planning on a plan's free space, for :func:`cocol_dist.data.trajectories.generate_trajectories`:
shortest routes on a coarse grid over the free space eroded by the clearance (weighted to keep to the
middle of corridors), the plan's regions, a balanced partition of the free space among robots, the
viewpoints a robot visits and the closed tour through them."""

from __future__ import annotations

from typing import Dict, Iterable, List, Optional, Sequence

import networkx as nx
import numpy as np
from scipy import ndimage, sparse
from scipy.sparse import csgraph

from .floorplan import FloorPlan

#: Routes are planned on a grid with about this many cells along the larger image side.
PLANNER_CELLS = 180
#: Edge cost factor 1 + WALL_COST * clearance / distance-to-wall: routes keep to the middle.
WALL_COST = 2.0
#: Rounds of the balanced partition (seeds to cell centroids, offsets against excess area).
PARTITION_ITERATIONS = 30
#: Offset growth per round, in cell radii per unit of relative excess area.
PARTITION_GAIN = 0.3
#: In the "high" scenario a route's edges outside the robot's own part cost this many times more.
OUTSIDE_COST = 20.0
#: Watershed regions of a loaded plan are at least about this fraction of the larger side apart.
REGION_SPACING_FRACTION = 0.08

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
