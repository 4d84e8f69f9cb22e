"""Mixing rules (cocol_dist.mixing): row, matrix and is_uniform agree for every rule."""
import numpy as np
import pytest

import cocol_dist as cd
from cocol_dist.mixing import CustomMatrix, Metropolis, Uniform, metropolis_weights, mixing_rule, uniform_weights


@pytest.mark.parametrize("graph", [cd.topology.ring(5), cd.topology.star(4), cd.topology.grid(6),
                                   cd.topology.random_geometric(12, seed=1)])
def test_metropolis_rows_are_the_matrix_rows_bit_for_bit(graph):
    rule = Metropolis()
    W = rule.matrix(graph)
    assert np.array_equal(W, metropolis_weights(graph))
    for i in graph.nodes:
        row = rule.row(graph, i)
        assert list(row) == sorted(row) and set(row) == set(graph.adj[i]) | {i}
        assert all(W[i, j] == w for j, w in row.items())
    assert np.allclose(W.sum(0), 1) and np.allclose(W.sum(1), 1) and not rule.is_uniform


def test_uniform_is_the_exact_average_on_the_complete_graph_only():
    rule = Uniform()
    assert rule.is_uniform and rule.row(cd.topology.complete(4), 2) == {0: 0.25, 1: 0.25, 2: 0.25, 3: 0.25}
    with pytest.raises(cd.TopologyError, match="round 3: mixing weight row 0 is nonzero for non-neighbours"):
        rule.row(cd.topology.ring(4), 0, round=3)


def test_a_custom_matrix_is_computed_once_for_a_teams_rows_and_checked_per_row():
    calls = []

    def lazy(graph):
        calls.append(graph)
        n = graph.number_of_nodes()
        return 0.5 * np.eye(n) + 0.5 * metropolis_weights(graph)

    rule, graph = CustomMatrix(lazy), cd.topology.ring(6)
    rows = rule.rows(graph, range(6), round=0)
    assert len(calls) == 1 and np.array_equal(rule.matrix(graph), lazy(graph))
    graph.remove_edge(0, 1)  # the same graph object, changed: its rows follow, nothing stale is kept
    assert sorted(rule.row(graph, 0)) == [0, 5] and len(calls) == 4
    assert rows[0][0] == pytest.approx(0.5 + 0.5 / 3)
    with pytest.raises(cd.TopologyError, match="round 1: mixing matrix has shape \\(3, 3\\), expected \\(6, 6\\)"):
        CustomMatrix(lambda g: np.eye(3)).row(graph, 0, round=1)
    with pytest.raises(cd.TopologyError, match="callable graph"):
        CustomMatrix("metropolis")


def test_the_optimizers_weights_argument_becomes_a_rule():
    assert isinstance(mixing_rule(None), Metropolis)
    assert isinstance(mixing_rule(uniform_weights), Uniform)
    assert isinstance(mixing_rule(metropolis_weights), CustomMatrix)
    rule = Metropolis()
    assert mixing_rule(rule) is rule
