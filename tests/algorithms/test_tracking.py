"""Invariants that hold after every round with a doubly stochastic W (real gloo ranks)."""
import pytest
import torch

from harness import run_group
from workers import least_squares_run

N = 5


def _run(rank, n, algorithm, state, options, closure):
    return least_squares_run(rank, n, {"algorithm": algorithm, "lr": 0.2, "rounds": 12, "options": options,
                                       "snapshot_state": state, "snapshot_every_step": True, "closure": closure,
                                       "topology": "random-varying"})


@pytest.mark.parametrize("algorithm,tracker,gradient,options,closure", [
    ("cocol", "y", "g_anchor", {"inner": "sgd"}, False),
    ("cocol", "y", "g_anchor", {"inner": "adam", "tracking_gradient": "fresh"}, True),
    ("dsgt", "y", "g_prev", {}, False),
])
def test_tracker_sum_equals_gradient_sum_after_every_step(algorithm, tracker, gradient, options, closure):
    results = run_group(_run, N, algorithm, (tracker, gradient), options, closure)
    steps = len(results[0]["states"])
    assert steps >= 12
    for s in range(steps):
        y_sum = sum(r["states"][s][tracker] for r in results)
        g_sum = sum(r["states"][s][gradient] for r in results)
        assert torch.allclose(y_sum, g_sum, atol=1e-12, rtol=0), s
    # the trackers are not trivially equal to the local gradients: they mix
    last = results[0]["states"][-1]
    assert (last[tracker] - last[gradient]).abs().max() > 1e-6


def test_kgt_corrections_sum_to_zero():
    results = run_group(_run, N, "kgt", ("correction",), {}, False)
    for s in range(len(results[0]["states"])):
        c = [r["states"][s]["correction"] for r in results]
        if c[0] is None:
            continue
        assert torch.allclose(sum(c), torch.zeros_like(c[0]), atol=1e-12)
    assert results[0]["states"][-1]["correction"].abs().max() > 1e-6
