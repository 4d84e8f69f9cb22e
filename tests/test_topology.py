"""Tests for cocol_dist.topology (pure in-process, no torch.distributed)."""

import math
import pickle

import networkx as nx
import numpy as np
import pytest

import cocol_dist.topology as cd_topology

from cocol_dist.topology import (
    Resampled,
    Static,
    TimeVarying,
    TopologyError,
    algebraic_connectivity,
    as_schedule,
    check_graph,
    complete,
    disk,
    graph_hash,
    metropolis_row,
    metropolis_weights,
    random_geometric,
    random_geometric_schedule,
    resampled,
    ring,
    unreliable,
)


def edge_set(g):
    return {(min(u, v), max(u, v)) for u, v in g.edges()}


# ---------------------------------------------------------------- ring / complete


@pytest.mark.parametrize("n", [3, 4, 7, 10])
def test_ring_is_cycle(n):
    g = ring(n)
    assert sorted(g.nodes) == list(range(n))
    assert g.number_of_edges() == n
    assert all(d == 2 for _, d in g.degree())
    assert nx.number_of_selfloops(g) == 0


def test_ring_small_n():
    g2 = ring(2)
    assert sorted(g2.nodes) == [0, 1] and edge_set(g2) == {(0, 1)}
    g1 = ring(1)
    assert list(g1.nodes) == [0]
    assert g1.number_of_edges() == 0  # nx.cycle_graph(1) would have a self-loop


@pytest.mark.parametrize("n", [1, 2, 5, 9])
def test_complete_edges(n):
    g = complete(n)
    assert sorted(g.nodes) == list(range(n))
    assert g.number_of_edges() == n * (n - 1) // 2


@pytest.mark.parametrize("bad", [0, -3, 2.5, True])
def test_ring_complete_reject_bad_n(bad):
    with pytest.raises(TopologyError):
        ring(bad)
    with pytest.raises(TopologyError):
        complete(bad)


# ---------------------------------------------------------------- disk


def test_disk_hand_placed_points():
    # 0 at origin, 1 at distance 1 (exactly on the radius), 2 at distance 2
    # from 1, 3 far away.
    pts = [[0.0, 0.0], [1.0, 0.0], [1.0, 2.0], [10.0, 10.0]]
    g = disk(pts, 1.0)
    assert sorted(g.nodes) == [0, 1, 2, 3]
    assert edge_set(g) == {(0, 1)}  # boundary distance is included
    assert g.graph["radius"] == 1.0
    assert g.nodes[2]["pos"] == (1.0, 2.0)
    assert isinstance(g.nodes[0]["pos"], tuple)
    assert nx.number_of_selfloops(g) == 0

    g = disk(pts, 2.0)
    assert edge_set(g) == {(0, 1), (1, 2)}  # |p0-p2| = sqrt(5) > 2
    g = disk(pts, math.sqrt(5))
    assert edge_set(g) == {(0, 1), (1, 2), (0, 2)}


def test_disk_3d_and_zero_radius():
    pts = np.array([[0, 0, 0], [0, 0, 0.5], [0, 3, 0]], dtype=float)
    assert edge_set(disk(pts, 0.5)) == {(0, 1)}
    g = disk(pts, 0.0)
    assert g.number_of_edges() == 0 and g.number_of_nodes() == 3


def test_disk_matches_brute_force():
    rng = np.random.default_rng(3)
    pts = rng.uniform(size=(30, 2))
    r = 0.3
    expected = {
        (i, j)
        for i in range(30)
        for j in range(i + 1, 30)
        if np.linalg.norm(pts[i] - pts[j]) <= r
    }
    assert edge_set(disk(pts, r)) == expected


def test_disk_rejects_bad_input():
    with pytest.raises(TopologyError, match="shape"):
        disk([1.0, 2.0, 3.0], 1.0)
    with pytest.raises(TopologyError, match="radius"):
        disk([[0.0, 0.0]], -1.0)


# ---------------------------------------------------------------- algebraic connectivity


def test_lambda2_cycle_exact():
    assert algebraic_connectivity(nx.cycle_graph(10)) == pytest.approx(
        2 - 2 * math.cos(2 * math.pi / 10), abs=1e-9
    )


def test_lambda2_known_graphs():
    assert algebraic_connectivity(nx.complete_graph(6)) == pytest.approx(6.0, abs=1e-9)
    assert algebraic_connectivity(nx.path_graph(5)) == pytest.approx(
        2 - 2 * math.cos(math.pi / 5), abs=1e-9
    )
    assert algebraic_connectivity(nx.star_graph(4)) == pytest.approx(1.0, abs=1e-9)


def test_lambda2_degenerate():
    assert algebraic_connectivity(ring(1)) == 0.0
    g = nx.Graph([(0, 1), (2, 3)])
    assert algebraic_connectivity(g) == 0.0
    # Node labels need not be 0..n-1 and insertion order must not matter.
    h = nx.relabel_nodes(nx.cycle_graph(10), {i: f"r{i}" for i in range(10)})
    assert algebraic_connectivity(h) == pytest.approx(
        algebraic_connectivity(nx.cycle_graph(10)), abs=1e-12
    )


# ---------------------------------------------------------------- random_geometric


@pytest.mark.parametrize("n", [10, 20, 50])
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_random_geometric_hits_target(n, seed):
    g = random_geometric(n, fiedler=1.0, tol=0.01, seed=seed)
    lam = algebraic_connectivity(g)
    assert abs(lam - 1.0) <= 0.01
    assert g.graph["fiedler"] == lam
    assert g.graph["seed"] == seed
    assert sorted(g.nodes) == list(range(n))
    assert nx.is_connected(g)
    # It really is the disk graph of its own positions and radius.
    pts = np.array([g.nodes[i]["pos"] for i in range(n)])
    assert pts.shape == (n, 2) and np.all((pts >= 0) & (pts <= 1))
    assert edge_set(disk(pts, g.graph["radius"])) == edge_set(g)


def test_random_geometric_other_targets():
    g = random_geometric(30, fiedler=3.0, tol=0.05, seed=5)
    assert abs(algebraic_connectivity(g) - 3.0) <= 0.05
    g = random_geometric(4, fiedler=1.0, tol=1e-6, seed=0)  # needs a star: λ₂ = 1
    assert abs(algebraic_connectivity(g) - 1.0) <= 1e-6


@pytest.mark.parametrize("n,seed", [(20, 42), (10, 0)])  # (10, 0) needs several redraws
def test_random_geometric_deterministic(n, seed):
    a = random_geometric(n, seed=seed)
    b = random_geometric(n, seed=seed)
    assert edge_set(a) == edge_set(b)
    assert [a.nodes[i]["pos"] for i in a] == [b.nodes[i]["pos"] for i in b]
    assert a.graph == b.graph


def test_random_geometric_seeds_differ():
    a = random_geometric(20, seed=1)
    b = random_geometric(20, seed=2)
    assert [a.nodes[i]["pos"] for i in a] != [b.nodes[i]["pos"] for i in b]
    assert edge_set(a) != edge_set(b)


def test_random_geometric_unattainable():
    with pytest.raises(TopologyError, match="unattainable"):
        random_geometric(5, fiedler=6.0)
    with pytest.raises(TopologyError, match="unattainable"):
        random_geometric(1, fiedler=1.0)
    # 3-node graphs only have λ₂ in {0, 1, 3}: 2 can never be hit.
    with pytest.raises(TopologyError, match="no radius"):
        random_geometric(3, fiedler=2.0, tol=0.01, seed=0, max_restarts=5)


def test_random_geometric_fast():
    import time

    start = time.perf_counter()
    g = random_geometric(100, seed=0)
    assert time.perf_counter() - start < 5.0  # ~10 ms typical; generous for CI
    assert abs(g.graph["fiedler"] - 1.0) <= 0.01


# ---------------------------------------------------------------- Metropolis


def assert_doubly_stochastic(W):
    assert W.dtype == np.float64
    np.testing.assert_array_equal(W, W.T)
    np.testing.assert_allclose(W.sum(axis=0), 1.0, atol=1e-12)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(W >= -1e-15)


@pytest.mark.parametrize(
    "graph",
    [ring(10), complete(5), nx.star_graph(6), nx.path_graph(7),
     random_geometric(25, seed=3), nx.Graph([(0, 1), (1, 2)])],
    ids=["ring", "complete", "star", "path", "rgg", "path3"],
)
def test_metropolis_doubly_stochastic(graph):
    W = metropolis_weights(graph)
    n = graph.number_of_nodes()
    assert W.shape == (n, n)
    assert_doubly_stochastic(W)
    # Zero exactly where there is no edge.
    for i in range(n):
        for j in range(n):
            if i != j and not graph.has_edge(i, j):
                assert W[i, j] == 0.0


def test_metropolis_ring_and_triangle():
    W = metropolis_weights(ring(10))
    for i in range(10):
        assert W[i, i] == pytest.approx(1 / 3)
        assert W[i, (i + 1) % 10] == pytest.approx(1 / 3)
        assert W[i, (i - 1) % 10] == pytest.approx(1 / 3)
    np.testing.assert_allclose(metropolis_weights(complete(3)), np.full((3, 3), 1 / 3))


def test_metropolis_star_values():
    W = metropolis_weights(nx.star_graph(3))  # hub 0 with degree 3
    assert W[0, 1] == pytest.approx(1 / 4)
    assert W[1, 1] == pytest.approx(3 / 4)
    assert W[0, 0] == pytest.approx(1 / 4)


def test_metropolis_isolated_node():
    g = nx.Graph()
    g.add_nodes_from(range(3))
    g.add_edge(0, 1)
    W = metropolis_weights(g)
    assert W[2, 2] == 1.0 and W[2, :2].sum() == 0.0
    assert W[0, 1] == 0.5
    assert metropolis_row(g, 2) == {2: 1.0}


def test_metropolis_row_matches_matrix():
    g = random_geometric(30, seed=11)
    W = metropolis_weights(g)
    for i in range(30):
        row = metropolis_row(g, i)
        assert set(row) == set(g.adj[i]) | {i}
        dense = np.zeros(30)
        for j, w in row.items():
            dense[j] = w
        np.testing.assert_array_equal(dense, W[i])


def test_metropolis_rejects_bad_graph():
    with pytest.raises(TopologyError):
        metropolis_weights(nx.Graph([(1, 2)]))  # labels not 0..n-1


# ---------------------------------------------------------------- resampled schedules


def counting_maker():
    calls = []

    def make(seed):
        calls.append(seed)
        return random_geometric(12, seed=seed)

    return make, calls


def test_resampled_same_round_same_graph_and_cached():
    make, calls = counting_maker()
    sched = resampled(make, seed=5)
    assert isinstance(sched, Resampled) and sched.time_varying is True
    g = sched(3)
    assert sched(3) is g
    assert len(calls) == 1  # second call served from the cache


def test_resampled_rounds_differ():
    sched = random_geometric_schedule(15, seed=0)
    hashes = {graph_hash(sched(r)) for r in range(6)}
    assert len(hashes) >= 5  # collisions are possible in principle, not 2 of 6


def test_resampled_period():
    make, calls = counting_maker()
    sched = resampled(make, seed=1, period=3)
    graphs = [sched(r) for r in range(9)]
    assert len(calls) == 3
    for epoch in range(3):
        assert graphs[3 * epoch] is graphs[3 * epoch + 1] is graphs[3 * epoch + 2]
    assert edge_set(graphs[0]) != edge_set(graphs[3])


def test_resampled_independent_objects_agree():
    a = random_geometric_schedule(20, seed=9, period=2)
    b = random_geometric_schedule(20, seed=9, period=2)
    for r in [0, 1, 2, 7, 100]:
        ga, gb = a(r), b(r)
        assert edge_set(ga) == edge_set(gb)
        assert graph_hash(ga) == graph_hash(gb)
    c = random_geometric_schedule(20, seed=10, period=2)
    assert graph_hash(c(0)) != graph_hash(a(0))


def test_resampled_derived_seed_depends_only_on_seed_and_epoch():
    seen = []
    sched = resampled(lambda s: (seen.append(s), ring(3))[1], seed=4, period=5)
    sched(0)
    sched(4)
    sched(12)  # epoch 2
    assert len(seen) == 2
    assert seen[0] == sched.epoch_seed(0) == resampled(ring, 4, 5).epoch_seed(0)
    assert seen[1] == sched.epoch_seed(2)
    assert sched.epoch_seed(0) != sched.epoch_seed(1)
    assert resampled(ring, 4).epoch_seed(0) != resampled(ring, 5).epoch_seed(0)


def test_resampled_cache_eviction_is_transparent():
    sched = random_geometric_schedule(10, seed=3)
    first = edge_set(sched(0))
    for r in range(1, 20):
        sched(r)
    assert edge_set(sched(0)) == first  # recomputed after eviction, same graph


def test_resampled_graphs_frozen():
    sched = random_geometric_schedule(10, seed=3)
    with pytest.raises(nx.NetworkXError):
        sched(0).add_edge(0, 9)


def test_resampled_validates():
    with pytest.raises(TopologyError, match="period"):
        resampled(ring, seed=0, period=0)
    with pytest.raises(TopologyError, match="seed"):
        resampled(ring, seed=-1)
    with pytest.raises(TopologyError, match="callable"):
        resampled(5, seed=0)
    with pytest.raises(TopologyError, match="round"):
        resampled(ring, seed=0)(-1)


def test_random_geometric_schedule_picklable():
    sched = random_geometric_schedule(10, seed=2, period=2)
    clone = pickle.loads(pickle.dumps(sched))
    assert graph_hash(clone(5)) == graph_hash(sched(5))


# ---------------------------------------------------------------- as_schedule


def test_as_schedule_static():
    g = ring(5)
    sched = as_schedule(g)
    assert isinstance(sched, Static)
    assert sched.time_varying is False
    assert sched(0) is g and sched(123) is g


def test_as_schedule_callable():
    fn = lambda r: ring(3) if r % 2 else complete(3)  # noqa: E731
    sched = as_schedule(fn)
    assert isinstance(sched, TimeVarying)
    assert sched.time_varying is True
    assert sched(0).number_of_edges() == 3
    assert edge_set(sched(1)) == edge_set(ring(3))

    rg = random_geometric_schedule(10, seed=0)
    assert as_schedule(rg) is rg and as_schedule(rg).time_varying is True
    st = as_schedule(ring(4))
    assert as_schedule(st) is st  # idempotent


def test_as_schedule_keeps_any_schedule_unchanged_static_or_not():
    class Fixed:  # a static schedule defined outside this module
        time_varying = False

        def __call__(self, round):
            return ring(4)

    fixed = Fixed()
    assert as_schedule(fixed) is fixed and as_schedule(fixed).time_varying is False
    flaky = unreliable(ring(4), 0.5)
    assert as_schedule(flaky) is flaky
    # a callable whose time_varying is not a flag is not a schedule: it is wrapped
    odd = lambda r: ring(3)  # noqa: E731
    odd.time_varying = "no"
    assert isinstance(as_schedule(odd), TimeVarying)


def test_all_lists_the_public_schedules():
    import cocol_dist.topology as topology

    for name in ("UnreliableLinks", "unreliable", "Schedule", "Static", "Resampled", "as_schedule"):
        assert name in topology.__all__
    assert all(hasattr(topology, name) for name in topology.__all__)


def test_as_schedule_rejects_other_types():
    with pytest.raises(TopologyError, match="list"):
        as_schedule([(0, 1)])
    with pytest.raises(TopologyError, match="str"):
        as_schedule("ring")


# ---------------------------------------------------------------- graph_hash


def test_graph_hash_order_invariant():
    a = nx.Graph()
    a.add_nodes_from(range(4))
    a.add_edges_from([(0, 1), (2, 3), (1, 2)])
    b = nx.Graph()
    b.add_nodes_from([3, 1, 0, 2])
    b.add_edges_from([(3, 2), (2, 1), (1, 0)])
    assert graph_hash(a) == graph_hash(b)
    assert graph_hash(nx.path_graph(4)) == graph_hash(a)


def test_graph_hash_sensitive_and_int64():
    base = graph_hash(ring(6))
    assert isinstance(base, int) and -(2 ** 63) <= base < 2 ** 63
    g = ring(6)
    g.add_edge(0, 3)
    assert graph_hash(g) != base
    g = ring(6)
    g.remove_edge(0, 1)
    assert graph_hash(g) != base
    h = ring(6)
    h.add_node(6)  # same edges, one more node
    assert graph_hash(h) != base
    assert graph_hash(ring(6)) == base  # stable


def test_graph_hash_fixed_value_across_processes():
    # blake2b, not the salted hash(): recompute in a fresh interpreter.
    import subprocess
    import sys

    out = subprocess.run(
        [sys.executable, "-c",
         "from cocol_dist.topology import graph_hash, ring; print(graph_hash(ring(7)))"],
        capture_output=True, text=True, check=True,
    ).stdout
    assert int(out) == graph_hash(ring(7))


def test_graph_hash_fits_torch_int64():
    torch = pytest.importorskip("torch")
    for g in [ring(5), complete(8), random_geometric(20, seed=0)]:
        h = graph_hash(g)
        assert torch.tensor(h, dtype=torch.int64).item() == h


# ---------------------------------------------------------------- check_graph


def test_check_graph_accepts_valid():
    g = ring(5)
    assert check_graph(g, 5) is g
    assert check_graph(g, 5, round=3, require_connected=True) is g
    check_graph(nx.Graph([(0, 1), (2, 3)]), 4)  # disconnected is fine unless required


def test_check_graph_wrong_size():
    with pytest.raises(TopologyError, match=r"^topology has 4 nodes but world size is 5$"):
        check_graph(ring(4), 5)
    with pytest.raises(TopologyError, match=r"^round 17: topology has 4 nodes"):
        check_graph(ring(4), 5, round=17)


def test_check_graph_wrong_labels():
    g = nx.relabel_nodes(ring(5), {0: 5})
    with pytest.raises(TopologyError, match=r"^graph nodes must be 0\.\.4, got \[1, 2, 3, 4, 5\]$"):
        check_graph(g, 5)
    with pytest.raises(TopologyError, match=r"^round 2: graph nodes must be 0\.\.4"):
        check_graph(g, 5, round=2)
    s = nx.relabel_nodes(ring(3), {0: "a"})
    with pytest.raises(TopologyError, match="graph nodes must be 0..2"):
        check_graph(s, 3)


def test_check_graph_self_loops():
    g = ring(4)
    g.add_edge(2, 2)
    with pytest.raises(TopologyError, match=r"self-loops at nodes \[2\]"):
        check_graph(g, 4)


@pytest.mark.parametrize("cls", [nx.DiGraph, nx.MultiGraph, nx.MultiDiGraph])
def test_check_graph_rejects_non_simple_types(cls):
    g = cls()
    g.add_edges_from([(0, 1), (1, 2)])
    with pytest.raises(TopologyError, match=cls.__name__):
        check_graph(g, 3)
    with pytest.raises(TopologyError, match="undirected networkx.Graph"):
        check_graph([(0, 1)], 2)


def test_check_graph_connectivity():
    g = nx.Graph([(0, 1), (2, 3)])
    with pytest.raises(TopologyError, match=r"disconnected \(components: \[\[0, 1\], \[2, 3\]\]\)"):
        check_graph(g, 4, require_connected=True)
    with pytest.raises(TopologyError, match=r"^round 9: .*disconnected"):
        check_graph(g, 4, round=9, require_connected=True)
    check_graph(ring(1), 1, require_connected=True)


def test_error_is_value_error():
    assert issubclass(TopologyError, ValueError)


# ---------------------------------------------------------------- topologies by name


# λ₂ = 1 is unattainable for one robot, and two robots have λ₂ 0 or 2, so the random ones start at 3.
@pytest.mark.parametrize("name,n", [(name, n) for name in cd_topology.TOPOLOGIES for n in (1, 2, 7, 12)
                                    if n >= 3 or not name.startswith("random")])
def test_every_named_topology_is_valid_and_deterministic(name, n):
    built = cd_topology.from_name(name, n, seed=4)
    schedule = as_schedule(built)
    assert schedule.time_varying == (name == "random-varying")
    for r in range(3):
        check_graph(schedule(r), n)
        assert graph_hash(schedule(r)) == graph_hash(as_schedule(cd_topology.from_name(name, n, seed=4))(r))


def test_named_shapes():
    assert edge_set(cd_topology.from_name("star", 5)) == {(0, 1), (0, 2), (0, 3), (0, 4)}
    assert edge_set(cd_topology.from_name("line", 4)) == {(0, 1), (1, 2), (2, 3)}
    assert edge_set(cd_topology.from_name("grid", 6)) == {(0, 1), (1, 2), (3, 4), (4, 5), (0, 3), (1, 4), (2, 5)}
    assert edge_set(cd_topology.from_name("grid", 5)) == edge_set(cd_topology.from_name("line", 5))  # prime
    assert edge_set(cd_topology.from_name("ring", 6)) == edge_set(ring(6))


def test_random_is_static_and_random_varying_is_redrawn():
    static = cd_topology.from_name("random", 10, seed=3)
    assert edge_set(static) == edge_set(random_geometric(10, fiedler=1.0, tol=0.01, seed=3))
    varying = cd_topology.from_name("random-varying", 10, seed=3)
    assert len({graph_hash(varying(r)) for r in range(4)}) > 1
    assert all(abs(algebraic_connectivity(varying(r)) - 1.0) <= 0.01 for r in range(4))


def test_unknown_topology_name_lists_the_valid_ones():
    with pytest.raises(TopologyError, match=r"unknown topology 'disk'; valid names: ring, complete, .*random-varying"):
        cd_topology.from_name("disk", 4)


# ---------------------------------------------------------------- the round cache


def test_cached_schedule_computes_each_round_once_and_freezes_it():
    calls = []

    def disk_of_round(r):
        calls.append(r)
        return ring(4) if r % 2 else complete(4)

    sched = cd_topology.cached_schedule(disk_of_round, size=2)
    assert sched.time_varying and as_schedule(sched) is sched
    assert sched(1) is sched(1) and calls == [1]
    assert nx.is_frozen(sched(1))
    sched(2), sched(3)
    sched(1)  # evicted by rounds 2 and 3: computed again, the same graph
    assert calls == [1, 2, 3, 1] and edge_set(sched(1)) == edge_set(ring(4))
    with pytest.raises(TopologyError, match="callable round -> graph"):
        cd_topology.cached_schedule(ring(3))


def test_round_cache_pickles_without_its_values():
    cache = cd_topology.RoundCache(abs, size=3)
    assert cache(-4) == 4
    copy = pickle.loads(pickle.dumps(cache))
    assert copy(-5) == 5 and copy.size == 3
