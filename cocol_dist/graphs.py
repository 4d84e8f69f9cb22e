"""Graphs over a team of ``n`` robots (ranks ``0..n-1``): generators, λ₂, validation and fingerprints.

A topology is a plain, undirected :class:`networkx.Graph` whose nodes are the ranks, as in Bluefog.
Every rank builds it locally, so everything here is deterministic given its arguments (seeded numpy
generators, no Python ``hash()``) and all ranks agree on the graph without exchanging it;
:func:`graph_hash` gives a cheap way to verify that they do. Only numpy and networkx are needed.
"""

from __future__ import annotations

import hashlib
import math
import numbers
import operator
from typing import Dict, List, Optional

import networkx as nx
import numpy as np

__all__ = [
    "TopologyError",
    "ring",
    "complete",
    "star",
    "line",
    "grid",
    "disk",
    "algebraic_connectivity",
    "random_geometric",
    "graph_hash",
    "check_graph",
]


class TopologyError(ValueError):
    """A topology is malformed, inconsistent with the world, or unattainable."""


# ---------------------------------------------------------------------------
# small argument helpers


def _positive_int(value, name: str, minimum: int = 1) -> int:
    # bool is an int subclass; ring(True) is almost certainly a bug.
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise TopologyError(f"{name} must be an integer, got {type(value).__name__}")
    value = int(value)
    if value < minimum:
        raise TopologyError(f"{name} must be >= {minimum}, got {value}")
    return value


def _round_index(round) -> int:
    try:
        r = operator.index(round)
    except TypeError:
        raise TopologyError(
            f"round must be an integer, got {type(round).__name__}"
        ) from None
    if r < 0:
        raise TopologyError(f"round must be >= 0, got {r}")
    return r


def _short_list(items, limit: int = 12) -> str:
    # Error messages stay one line even for large teams.
    items = list(items)
    if len(items) <= limit:
        return repr(items)
    return repr(items[:limit])[:-1] + f", ... ({len(items)} total)]"


def _sorted_nodes(nodes) -> list:
    try:
        return sorted(nodes)
    except TypeError:  # mixed label types
        return sorted(nodes, key=repr)


# ---------------------------------------------------------------------------
# static graphs


def ring(n: int) -> nx.Graph:
    """Ring over ``n`` nodes; degenerates to one edge (n=2) or one node (n=1).

    ``nx.cycle_graph`` is avoided for n < 3: for n=1 it adds a self-loop and
    for n=2 it is still a single edge only by accident of simple graphs.
    """
    n = _positive_int(n, "n")
    if n >= 3:
        return nx.cycle_graph(n)
    return nx.path_graph(n)  # n=2: edge 0-1; n=1: lone node


def complete(n: int) -> nx.Graph:
    """Complete graph over ``n`` nodes (all-to-all)."""
    return nx.complete_graph(_positive_int(n, "n"))


def star(n: int) -> nx.Graph:
    """Star over ``n`` nodes: node 0 is the hub, every other node is a leaf."""
    return nx.star_graph(_positive_int(n, "n") - 1)


def line(n: int) -> nx.Graph:
    """Path ``0 - 1 - ... - n-1``."""
    return nx.path_graph(_positive_int(n, "n"))


def grid(n: int) -> nx.Graph:
    """4-neighbour grid of ``rows x cols = n`` nodes, numbered row by row.

    ``rows`` is the largest divisor of ``n`` not above ``sqrt(n)``, so the grid
    is as square as ``n`` allows (12 -> 3x4; a prime n is a single row, i.e.
    :func:`line`).
    """
    n = _positive_int(n, "n")
    rows = max(d for d in range(1, math.isqrt(n) + 1) if n % d == 0)
    cols = n // rows
    graph = nx.Graph()
    graph.add_nodes_from(range(n))
    for r in range(rows):
        for c in range(cols):
            i = r * cols + c
            if c + 1 < cols:
                graph.add_edge(i, i + 1)
            if r + 1 < rows:
                graph.add_edge(i, i + cols)
    return graph


def _pairwise_distances(points: np.ndarray) -> np.ndarray:
    # Explicit differences rather than the |a|^2+|b|^2-2ab trick: the latter
    # loses precision and can disagree between disk() and the radius search
    # in random_geometric(), which relies on identical thresholds.
    diff = points[:, None, :] - points[None, :, :]
    return np.sqrt(np.einsum("ijk,ijk->ij", diff, diff))


def _as_points(positions) -> np.ndarray:
    points = np.asarray(positions, dtype=np.float64)
    if points.ndim != 2 or points.shape[0] < 1:
        raise TopologyError(
            f"positions must have shape (n, dim) with n >= 1, got {points.shape}"
        )
    if not np.all(np.isfinite(points)):
        raise TopologyError("positions must be finite")
    return points


def _disk_from_points(points: np.ndarray, dist: np.ndarray, radius: float) -> nx.Graph:
    n = points.shape[0]
    graph = nx.Graph(radius=float(radius))
    graph.add_nodes_from((i, {"pos": tuple(float(x) for x in points[i])}) for i in range(n))
    iu, ju = np.triu_indices(n, k=1)  # i < j: no self-loops, each pair once
    close = dist[iu, ju] <= radius
    graph.add_edges_from(zip(iu[close].tolist(), ju[close].tolist()))
    return graph


def disk(positions, radius: float) -> nx.Graph:
    """Unit-disk graph: edge i-j iff ``||p_i - p_j|| <= radius``.

    ``positions`` is array-like of shape (n, dim).  Node ``i`` carries
    ``pos`` (a tuple) and ``graph.graph['radius']`` records the radius.
    """
    points = _as_points(positions)
    radius = float(radius)
    if not (radius >= 0 and math.isfinite(radius)):
        raise TopologyError(f"radius must be finite and >= 0, got {radius}")
    return _disk_from_points(points, _pairwise_distances(points), radius)


# ---------------------------------------------------------------------------
# spectral quantities


def _lambda2_dense(adjacency: np.ndarray) -> float:
    # Smallest-but-one eigenvalue of L = D - A; dense eigvalsh is exact to
    # machine precision and fast for team sizes (n <= a few hundred).
    lap = np.diag(adjacency.sum(axis=1)) - adjacency
    return max(float(np.linalg.eigvalsh(lap)[1]), 0.0)


def algebraic_connectivity(graph: nx.Graph) -> float:
    """Exact λ₂ (Fiedler value) of the unnormalised Laplacian ``D - A``.

    Computed from the dense spectrum with ``numpy.linalg.eigvalsh``.  It is
    exact on purpose: the reference codebase estimated λ₂ with Lanczos at
    ``tol=1e-3``, which overestimates λ₂ for N >= 50, so its "fiedler=1"
    graphs were sparser than claimed.  Returns 0.0 for disconnected graphs and
    for a single node.  Edge weights, parallel edges and self-loops are
    ignored (the graph is treated as simple).
    """
    if graph.is_directed():
        raise TopologyError(
            f"algebraic connectivity needs an undirected graph, got {type(graph).__name__}"
        )
    n = graph.number_of_nodes()
    if n <= 1 or not nx.is_connected(graph):
        return 0.0
    adjacency = nx.to_numpy_array(graph, weight=None)
    np.fill_diagonal(adjacency, 0.0)
    adjacency = (adjacency != 0).astype(np.float64)
    return _lambda2_dense(adjacency)


def random_geometric(
    n: int,
    fiedler: float = 1.0,
    tol: float = 0.01,
    seed: Optional[int] = None,
    max_restarts: int = 50,
) -> nx.Graph:
    """Random disk graph in the unit square with λ₂ within ``fiedler ± tol``.

    Positions are drawn uniformly in [0, 1]² from
    ``numpy.random.default_rng(seed)``; the radius is then found by bisection,
    using that λ₂ is non-decreasing in the radius.  λ₂(r) is a step function
    that only changes at pairwise distances, so the bisection runs over the
    sorted distances and needs O(log n) exact eigen-solves.  A step can jump
    over the target window; positions are then redrawn from the same
    generator (so the result stays a pure function of ``seed``), up to
    ``max_restarts`` times.

    The result is a :func:`disk` graph with ``graph.graph['fiedler']`` (exact
    λ₂) and ``graph.graph['seed']``.  Raises :class:`TopologyError` when the
    window is unattainable (λ₂ of n nodes lies in [0, n]) or not found.
    """
    n = _positive_int(n, "n")
    fiedler = float(fiedler)
    tol = float(tol)
    max_restarts = _positive_int(max_restarts, "max_restarts", minimum=0)
    if not math.isfinite(fiedler) or not (tol >= 0 and math.isfinite(tol)):
        raise TopologyError(f"need finite fiedler and tol >= 0, got {fiedler}, {tol}")
    lo, hi = fiedler - tol, fiedler + tol
    # λ₂ ranges over [0, n] (n for the complete graph; 0 for n=1).
    top = float(n) if n > 1 else 0.0
    if lo > top or hi < 0:
        raise TopologyError(
            f"fiedler {fiedler}±{tol} is unattainable for n={n} (λ₂ lies in [0, {top:g}])"
        )

    rng = np.random.default_rng(seed)
    for _ in range(max_restarts + 1):
        points = rng.uniform(0.0, 1.0, size=(n, 2))
        dist = _pairwise_distances(points)
        radius = _search_radius(dist, lo, hi)
        if radius is None:
            continue  # the window fell between two steps for this draw
        graph = _disk_from_points(points, dist, radius)
        lam = algebraic_connectivity(graph)
        # Re-checked on the actual graph so graph['fiedler'] is what callers
        # would compute themselves.
        if lo <= lam <= hi:
            graph.graph["fiedler"] = lam
            graph.graph["seed"] = seed
            return graph
    raise TopologyError(
        f"no radius gives λ₂ within {fiedler}±{tol} for n={n} "
        f"after {max_restarts + 1} position draws (seed={seed})"
    )


def _search_radius(dist: np.ndarray, lo: float, hi: float) -> Optional[float]:
    """Radius whose disk graph has λ₂ in [lo, hi], or None if it is jumped over."""
    n = dist.shape[0]
    if n == 1:
        return 0.0 if lo <= 0.0 <= hi else None
    thresholds = np.unique(dist[np.triu_indices(n, k=1)])
    m = thresholds.size

    # Level k in 0..m keeps the pairs with distance <= thresholds[k-1]
    # (level 0: none).  λ₂ is monotone in k, so bisect for the first level
    # with λ₂ >= lo.
    off_diag = ~np.eye(n, dtype=bool)
    cache: Dict[int, float] = {}

    def lam(k: int) -> float:
        if k not in cache:
            if k == 0:
                cache[k] = 0.0
            else:
                adj = ((dist <= thresholds[k - 1]) & off_diag).astype(np.float64)
                cache[k] = _lambda2_dense(adj)
        return cache[k]

    if lam(0) >= lo:
        k = 0
    else:
        if lam(m) < lo:
            return None
        below, above = 0, m  # invariant: lam(below) < lo <= lam(above)
        while above - below > 1:
            mid = (below + above) // 2
            if lam(mid) >= lo:
                above = mid
            else:
                below = mid
        k = above
    if lam(k) > hi:
        return None
    # Pick a radius inside the step, away from both distances, so that
    # rounding in disk() cannot add or drop a pair.
    if k == 0:
        return float(thresholds[0]) / 2.0
    if k == m:
        return float(thresholds[m - 1])
    return (float(thresholds[k - 1]) + float(thresholds[k])) / 2.0


# ---------------------------------------------------------------------------
# validation and fingerprints


def graph_hash(graph: nx.Graph) -> int:
    """Deterministic signed int64 fingerprint of (n, edge set).

    Uses blake2b rather than ``hash()``, which is salted per process, so
    ranks can all-reduce the value (it fits ``torch.int64``) to check that
    they agree on the topology.  Insertion order and edge orientation do not
    matter; node and edge attributes are ignored.  Nodes must be integers.
    """
    try:
        edges = sorted(
            (min(u, v), max(u, v))
            for u, v in ((operator.index(a), operator.index(b)) for a, b in graph.edges())
        )
    except TypeError:
        raise TopologyError("graph_hash needs integer node labels") from None
    data = np.array([graph.number_of_nodes(), len(edges)] + [x for e in edges for x in e],
                    dtype="<i8")
    digest = hashlib.blake2b(b"cocol_dist.topology/v1" + data.tobytes(), digest_size=8).digest()
    return int.from_bytes(digest, "little", signed=True)


def check_graph(
    graph,
    world_size: int,
    round: Optional[int] = None,
    require_connected: bool = False,
) -> nx.Graph:
    """Validate a topology for a world of ``world_size`` ranks; returns it.

    Requires an undirected simple ``nx.Graph`` (no DiGraph/MultiGraph, no
    self-loops) with nodes exactly ``0..world_size-1`` and, optionally,
    connectivity.  Messages are prefixed with ``round R: `` when ``round``
    is given.
    """
    prefix = "" if round is None else f"round {round}: "

    def fail(msg: str):
        raise TopologyError(prefix + msg)

    if not isinstance(graph, nx.Graph) or graph.is_directed() or graph.is_multigraph():
        fail(f"topology must be an undirected networkx.Graph, got {type(graph).__name__}")
    n = graph.number_of_nodes()
    if n != world_size:
        fail(f"topology has {n} nodes but world size is {world_size}")
    expected = set(range(world_size))
    if set(graph.nodes) != expected:
        fail(f"graph nodes must be 0..{world_size - 1}, got "
             f"{_short_list(_sorted_nodes(graph.nodes))}")
    loops = sorted(u for u, v in nx.selfloop_edges(graph))
    if loops:
        fail(f"topology has self-loops at nodes {_short_list(loops)}")
    if require_connected and n > 0 and not nx.is_connected(graph):
        components: List[List[int]] = sorted(sorted(c) for c in nx.connected_components(graph))
        fail(f"topology is disconnected (components: {_short_list(components)})")
    return graph
