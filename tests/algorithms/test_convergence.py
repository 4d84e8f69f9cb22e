"""Heterogeneous least squares fᵢ(θ) = ½‖Aᵢθ − bᵢ‖² on 5 real gloo ranks, full gradients.

Gradient tracking (DSGT, CoCoL, K-GT) and ADMM (DiNNO) must bring every rank to the team optimum
θ* = (Σ AᵢᵀAᵢ)⁻¹ Σ Aᵢᵀbᵢ; tolerance ‖θᵢ − θ*‖ < 1e-8 after 300 rounds (float64; they reach ~1e-15 on
the ring). DSGD with a constant step stops at a biased point: the gap it leaves is what tracking removes.
"""
import pytest

from harness import run_group
from workers import least_squares_run

N, ROUNDS, LR = 5, 300, 0.3
CONFIGS = {
    "cocol": {"inner": "sgd"},
    "dinno": {"inner": "sgd", "rho_scaling": 1.0},
    "dsgt": {},
    "kgt": {},
    "dsgd": {},
}


def _all_algorithms(rank, n, topology):
    return {alg: least_squares_run(rank, n, {"algorithm": alg, "lr": LR, "rounds": ROUNDS, "options": opts,
                                             "topology": topology})
            for alg, opts in CONFIGS.items()}


@pytest.mark.parametrize("topology", ["ring", "random-varying"])
def test_tracking_methods_reach_the_global_minimizer_and_dsgd_does_not(topology):
    results = run_group(_all_algorithms, N, topology, timeout=150)
    theta_star = results[0]["cocol"]["optimum"]
    start_gap = float(theta_star.norm())  # every rank starts at θ = 0
    for alg in CONFIGS:
        gaps = [float((r[alg]["theta"] - theta_star).norm()) for r in results]
        if alg == "dsgd":
            # heterogeneity bias: DSGD gets closer but stalls far from θ*
            assert 1e-2 < max(gaps) < start_gap, (alg, gaps)
            if topology == "random-varying":
                continue  # a graph that changes every round moves DSGD's biased point every round
            # on a static graph it has stopped moving: a fixed point that is not θ*
            last, before = results[0][alg]["snapshots"][-1], results[0][alg]["snapshots"][-50]
            assert float((last - before).norm()) < 1e-6
        else:
            assert max(gaps) < 1e-8, (alg, topology, gaps)
