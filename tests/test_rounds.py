"""RoundPlanner: graph + mixing rule → this rank's per-round plan (pure, no processes)."""
import networkx as nx
import numpy as np
import pytest
import torch

import cocol_dist as cd
from cocol_dist.rounds import RoundPlanner, uniform_weights


def test_static_ring_plan_uses_metropolis_weights():
    plan = RoundPlanner(cd.topology.ring(6), 6, ranks=0).plan(3)
    assert plan.round == 3 and plan.neighbors == (1, 5)
    assert plan.weights == pytest.approx({0: 1 / 3, 1: 1 / 3, 5: 1 / 3})
    assert plan.graph_hash == cd.topology.graph_hash(cd.topology.ring(6))


def test_time_varying_plan_follows_the_schedule_and_may_be_disconnected():
    graphs = [cd.topology.ring(4), nx.empty_graph(4)]
    planner = RoundPlanner(lambda k: graphs[k % 2], 4, ranks=2)
    assert planner.plan(0).neighbors == (1, 3)
    isolated = planner.plan(1)
    assert isolated.neighbors == () and isolated.weights == {2: 1.0}


def test_custom_weights_must_be_doubly_stochastic_and_respect_the_graph():
    ring = cd.topology.ring(4)

    def rows_only(g):
        return np.array([[0.5, 0.5, 0, 0], [0.1, 0.8, 0.1, 0], [0, 0.5, 0.5, 0], [0.5, 0, 0, 0.5]])

    with pytest.raises(cd.TopologyError, match="doubly stochastic"):
        RoundPlanner(ring, 4, 0, weights=rows_only).plan(0)
    with pytest.raises(cd.TopologyError, match="nonzero for non-neighbours"):
        RoundPlanner(ring, 4, 0, weights=uniform_weights).plan(0)
    assert RoundPlanner(cd.topology.complete(4), 4, 1, weights=uniform_weights).plan(0).weights[1] == 0.25


def test_static_graph_of_wrong_size_or_disconnected_is_refused():
    with pytest.raises(cd.TopologyError, match="world size is 5"):
        RoundPlanner(cd.topology.ring(4), 5, 0)
    with pytest.raises(cd.TopologyError, match="disconnected"):
        RoundPlanner(nx.empty_graph(3), 3, 0)
    with pytest.raises(cd.TopologyError, match="topology is required"):
        RoundPlanner(None, 3, 0)


def test_a_team_plan_holds_every_robots_row_and_the_same_rows_as_each_robots_own_plan():
    graph = cd.topology.star(4)
    team = RoundPlanner(graph, 4, range(4)).plan(2)
    assert team.ranks == (0, 1, 2, 3) and team.neighbors_of == ((1, 2, 3), (0,), (0,), (0,))
    for i in range(4):
        assert team.rows[i] == RoundPlanner(graph, 4, i).plan(2).weights
    like = torch.zeros(1, dtype=torch.float32)
    assert team.degrees(like).tolist() == [[3.0], [1.0], [1.0], [1.0]]
    W = team.weight_matrix(like)
    assert W.dtype == torch.float32 and torch.equal(W, torch.tensor(cd.topology.metropolis_weights(graph),
                                                                  dtype=torch.float32))
    assert team.adjacency(like).sum().item() == 6
    with pytest.raises(ValueError, match="plan for one robot, this one holds 4"):
        team.neighbors


def test_a_static_plan_is_built_once_and_only_its_round_changes():
    planner = RoundPlanner(cd.topology.ring(5), 5, range(5))
    first, later = planner.plan(0), planner.plan(7)
    assert later.round == 7 and later.rows is first.rows
    assert later.weight_matrix(torch.zeros(1)) is first.weight_matrix(torch.zeros(1))  # derived tensors shared


def test_one_robots_rows_of_a_robot_plan_cannot_make_a_team_matrix():
    plan = RoundPlanner(cd.topology.ring(4), 4, 1).plan(0)
    with pytest.raises(ValueError, match="needs every robot of the team in this process"):
        plan.weight_matrix(torch.zeros(1))
