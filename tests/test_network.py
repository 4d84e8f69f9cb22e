"""The exchange path over real gloo groups: mixing, header checks, timeouts, gather."""
import os
import time

import pytest
import torch

import cocol_dist as cd
from cocol_dist.network import HEADER_BYTES, ProcessGroupNetwork, RoundPlan
from cocol_dist.rounds import RoundPlanner
from harness import run_group
from workers import make_topology


def _zero_gradient_mixing(rank, n, kind, rounds):
    # DSGD on a loss with zero gradient is pure gossip: x ← W x.
    x = torch.nn.Parameter(torch.randn(7, generator=torch.Generator().manual_seed(rank), dtype=torch.float64))
    start = x.detach().clone()
    opt = cd.DecentralizedOptimizer([x], algorithm="dsgd", topology=make_topology(kind, n), lr=0.1)
    trajectory = []
    for _ in range(rounds):
        opt.zero_grad()
        (0.0 * x.sum()).backward()
        opt.step()
        trajectory.append(x.detach().clone())
    return start, torch.stack(trajectory)


@pytest.mark.parametrize("kind", ["ring", "random-varying"])
def test_pure_mixing_reaches_exact_average_and_preserves_it(kind):
    n = 5
    results = run_group(_zero_gradient_mixing, n, kind, 150)
    starts = torch.stack([s for s, _ in results])
    traj = torch.stack([t for _, t in results])  # (rank, round, d)
    average = starts.mean(0)
    # doubly stochastic W: the network average is the same after every round
    assert torch.allclose(traj.mean(0), average.expand_as(traj.mean(0)), atol=1e-13, rtol=0)
    # and every rank converges to it
    assert (traj[:, -1] - average).abs().max() < 1e-9
    assert (traj[:, 0] - average).abs().max() > 1e-2  # it did start apart


def _exchange_once(rank, n, graph_for_rank, numel_for_rank, round_for_rank, silent_rank=None):
    if rank == silent_rank:
        time.sleep(4)
        return None
    net = ProcessGroupNetwork()
    planner = RoundPlanner(graph_for_rank(rank, n), n, rank)
    vec = torch.ones(numel_for_rank(rank))
    net.exchange([vec], planner.plan(round_for_rank(rank)), net.new_counter())
    return "exchanged"


def test_graph_disagreement_names_both_ranks():
    def graph(r, n):
        return cd.topology.ring(n) if r == 0 else cd.topology.complete(n)

    errors = run_group(_exchange_once, 4, graph, lambda r: 5, lambda r: 0, comm_timeout=3, expect_failure=True)
    name, msg = errors[1]
    assert name == "MessageMismatch"
    assert "rank 1 and rank 0 disagree on the graph of round 0" in msg


def test_model_size_mismatch_is_reported_before_the_payload():
    errors = run_group(_exchange_once, 3, lambda r, n: cd.topology.ring(n), lambda r: 10 if r == 0 else 12,
                       lambda r: 0, comm_timeout=3, expect_failure=True)
    name, msg = errors[0]
    assert name == "MessageMismatch"
    assert "expects 10 torch.float32 entries from rank 1, which sent 12" in msg


def test_robot_a_round_behind_is_named():
    errors = run_group(_exchange_once, 3, lambda r, n: cd.topology.ring(n), lambda r: 4,
                       lambda r: 3 if r == 2 else 4, comm_timeout=3, expect_failure=True)
    assert errors[2][0] == "MessageMismatch"
    assert "rank 2 is at round 3 but rank 0 sent round 4" in errors[2][1]


def test_silent_neighbour_fails_fast_naming_it():
    t0 = time.monotonic()
    errors = run_group(_exchange_once, 3, lambda r, n: cd.topology.ring(n), lambda r: 4, lambda r: 0, 1,
                       comm_timeout=1.5, expect_failure=True)
    assert time.monotonic() - t0 < 15
    for r in (0, 2):
        name, msg = errors[r]
        assert name == "NeighborTimeout"
        assert f"rank {r}, round 0" in msg and "neighbour rank 1" in msg


def _gather(rank, n):
    net = ProcessGroupNetwork()
    counter = net.new_counter()
    got = net.gather(torch.full((3,), float(rank)), counter, round=2)
    return got, counter.summary("monitor"), counter.summary("algorithm")


def test_gather_collects_in_rank_order_and_counts_as_monitoring():
    n = 4
    results = run_group(_gather, n)
    got, monitor, algorithm = results[0]
    assert [float(v[0]) for v in got] == [0.0, 1.0, 2.0, 3.0]
    assert all(r[0] is None for r in results[1:])
    assert monitor["bytes_received"] == (n - 1) * (3 * 4 + HEADER_BYTES)
    assert results[1][1]["bytes_sent"] == 3 * 4 + HEADER_BYTES
    assert algorithm["bytes_sent"] == 0 and algorithm["bytes_received"] == 0


def test_inbox_mix_is_rank_ordered_weighted_sum():
    from cocol_dist.network import Inbox
    plan = RoundPlan.for_robot(round=0, rank=1, weights={2: 0.25, 1: 0.5, 0: 0.25}, graph_hash=0, world_size=3)
    assert plan.neighbors == (0, 2) and plan.degree == 2
    inbox = Inbox(plan, own=[torch.tensor([[2.0]])], received={0: [torch.tensor([4.0])], 2: [torch.tensor([8.0])]})
    assert inbox.mix()[0].item() == 0.25 * 4 + 0.5 * 2 + 0.25 * 8
    assert inbox.neighbor_sum()[0].item() == 12.0
    assert plan.degrees(torch.zeros(1, dtype=torch.float64)).tolist() == [[2.0]]


def _crashing_neighbour(rank, n):
    if rank == 1:
        time.sleep(0.5)
        os._exit(3)  # dies without a word
    return _exchange_once(rank, n, lambda r, n: cd.topology.ring(n), lambda r: 4, lambda r: 0)


def test_crashed_neighbour_is_named_at_once_not_after_the_timeout():
    t0 = time.monotonic()
    errors = run_group(_crashing_neighbour, 3, comm_timeout=60, expect_failure=True)
    assert time.monotonic() - t0 < 30  # far below the 60 s timeout
    for r in (0, 2):
        name, msg = errors[r]
        assert name == "NeighborTimeout" and "neighbour rank 1" in msg and f"rank {r}, round 0" in msg, msg


def _mixed(rank, n):
    net = ProcessGroupNetwork()
    plan = RoundPlanner(cd.topology.ring(n), n, rank).plan(0)
    try:
        net.exchange([torch.zeros(2), torch.zeros(2, dtype=torch.float64)], plan, net.new_counter())
    except TypeError as exc:
        return str(exc)


def test_exchange_refuses_vectors_of_mixed_dtypes():
    assert "one floating dtype" in run_group(_mixed, 2)[0]


def test_a_different_dtype_is_reported_like_a_different_size():
    errors = run_group(_exchange_dtype, 2, comm_timeout=3, expect_failure=True)
    assert errors[0][0] == "MessageMismatch" and "which sent 4 torch.float64" in errors[0][1]


def _exchange_dtype(rank, n):
    net = ProcessGroupNetwork()
    plan = RoundPlanner(cd.topology.ring(n), n, rank).plan(0)
    net.exchange([torch.ones(4, dtype=torch.float32 if rank == 0 else torch.float64)], plan, net.new_counter())
