"""The algorithm contract: an abstract base, so an incomplete algorithm fails when it is built."""
import pytest
import torch

import cocol_dist as cd
from cocol_dist.algorithms import ALGORITHMS, Algorithm
from harness import run_group


class _NoUpdate(Algorithm):
    name = "no-update"

    def vectors_per_round(self):
        return 1


def test_an_algorithm_without_its_update_fails_at_construction():
    with pytest.raises(TypeError, match="abstract method.*local_update"):
        _NoUpdate(ctx=None)


@pytest.mark.parametrize("name", sorted(ALGORITHMS))
def test_every_shipped_algorithm_is_complete(name):
    assert not getattr(ALGORITHMS[name], "__abstractmethods__", None)


def test_degree_is_a_column_of_the_local_robots_on_both_backends():
    x = torch.nn.Parameter(torch.zeros(3, 2))
    sim = cd.DecentralizedOptimizer([x], algorithm="dinno", topology=cd.topology.star(3), lr=0.1,
                                    network=cd.SimNetwork(3))
    assert sim.degree().tolist() == [[2.0], [1.0], [1.0]]
    assert sim.flat.shape == (3, 2) and sim.degree().dtype == sim.flat.dtype


def _gloo_shapes(rank, n):
    x = torch.nn.Parameter(torch.zeros(2, 3))
    opt = cd.DecentralizedOptimizer([x], algorithm="dinno", topology=cd.topology.star(n), lr=0.1)
    return tuple(opt.flat.shape), opt.degree().tolist(), tuple(x.shape)


def test_a_gloo_process_is_a_team_of_one_robot():
    results = run_group(_gloo_shapes, 3)
    assert results == [((1, 6), [[2.0]], (2, 3)), ((1, 6), [[1.0]], (2, 3)), ((1, 6), [[1.0]], (2, 3))]
