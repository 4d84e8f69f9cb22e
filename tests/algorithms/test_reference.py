"""A single-process, plain-tensor reference of each algorithm's equations (all N robots as rows of X)
must reproduce the multi-process trajectory round by round (deterministic full gradients, float64)."""
import pytest
import torch

import cocol_dist as cd
from cocol_dist.algorithms import cocol, dinno, dsgt, kgt
from cocol_dist.quadratic import LeastSquares
from harness import run_group
from workers import least_squares_run, make_topology

N, ROUNDS, LR = 5, 8, 0.1


def gradients(problem, X):
    # ∇fᵢ(xᵢ) = Aᵢᵀ(Aᵢxᵢ − bᵢ) for every robot at once
    return torch.einsum("nmd,nm->nd", problem.A, torch.einsum("nmd,nd->nm", problem.A, X) - problem.b)


def mixing(kind, k):
    graph = make_topology(kind, N)
    graph = graph(k) if callable(graph) else graph
    return torch.tensor(cd.topology.metropolis_weights(graph)), torch.tensor(nx_adjacency(graph))


def nx_adjacency(graph):
    import networkx as nx
    return nx.to_numpy_array(graph, nodelist=range(N))


def reference(alg, problem, kind, opts):
    X = torch.zeros(N, problem.dim, dtype=torch.float64)

    def G(X):
        return gradients(problem, X)

    out = []
    if alg == "cocol":
        T, mu = opts["local_steps"], opts["mu"]
        y = g = G(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            anchor, Z = X.clone(), X.clone()
            for _ in range(T):
                Z = Z - LR * (G(Z) + y - g + mu * (Z - anchor))
            X = W @ Z
            g_new = G(X)
            y, g = W @ y + g_new - g, g_new
            out.append(X)
    elif alg == "dinno":
        T, rho0, s = opts["local_steps"], opts["rho"], opts["rho_scaling"]
        dual = torch.zeros_like(X)
        for k in range(ROUNDS):
            _, A = mixing(kind, k)
            rho, deg = rho0 * s ** (k + 1), A.sum(1, keepdim=True)
            dual = dual + rho * (deg * X - A @ X)
            pull = (deg * X + A @ X) / 2
            Z = X.clone()
            for _ in range(T):
                Z = Z - LR * (G(Z) + dual + 2 * rho * (deg * Z - pull))
            X = Z
            out.append(X)
    elif alg == "dsgt":
        y = g = G(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            if k > 0:
                g_new = G(X)
                y, g = W @ (y + g_new - g), g_new
            X = W @ (X - LR * y)
            out.append(X)
    elif alg == "kgt":
        T, alpha = opts["local_steps"], opts["outer_lr"]
        c = torch.zeros_like(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            Z = X.clone()
            for _ in range(T):
                Z = Z - LR * (G(Z) + c)
            Y = (X - Z) / (T * LR)
            c = c - Y + W @ Y
            X = W @ (X - T * LR * alpha * Y)
            out.append(X)
    elif alg == "dsgd":
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            X = W @ (X - LR * G(X))
            out.append(X)
    elif alg == "allreduce":
        for k in range(ROUNDS):
            X = X - LR * G(X).mean(0, keepdim=True)
            out.append(X)
    return torch.stack(out)  # (round, robot, d)


CASES = {
    "cocol": {"inner": "sgd", "local_steps": 3, "mu": 0.5},
    "dinno": {"inner": "sgd", "local_steps": 2, "rho": 0.4, "rho_scaling": 1.1},
    "dsgt": {},
    "kgt": {"local_steps": 3, "outer_lr": 0.7},
    "dsgd": {},
    "allreduce": {"inner": "sgd"},
}


def _run_cases(rank, n, kind):
    return {alg: least_squares_run(rank, n, {"algorithm": alg, "lr": LR, "rounds": ROUNDS, "topology": kind,
                                             "options": opts})
            for alg, opts in CASES.items()}


@pytest.mark.parametrize("kind", ["ring", "random-varying"])
def test_multiprocess_trajectories_match_the_equations(kind):
    results = run_group(_run_cases, N, kind, timeout=120)
    problem = LeastSquares.random(N)
    for alg, opts in CASES.items():
        hp = {k: v for k, v in opts.items() if k != "inner"}
        expected = reference(alg, problem, kind, hp)
        got = torch.stack([torch.stack(r[alg]["snapshots"]) for r in results], dim=1)
        assert got.shape == expected.shape, alg
        assert torch.allclose(got, expected, atol=1e-12, rtol=1e-10), (alg, (got - expected).abs().max())
        assert (expected[-1] - expected[0]).abs().max() > 1e-3  # the trajectory really moves


def functional_core(alg, problem, kind, opts):
    """The team's trajectory from the algorithms' functional cores (the functions beside each class),
    all N robots as rows, mixing as matrix products and plain gradient steps."""
    X = torch.zeros(N, problem.dim, dtype=torch.float64)

    def G(X):
        return gradients(problem, X)

    out = []
    if alg == "cocol":
        y = g = G(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            anchor, Z = X.clone(), X.clone()
            for _ in range(opts["local_steps"]):
                Z = Z - LR * cocol.local_direction(G(Z), Z, anchor, y, g, opts["mu"])
            X = W @ Z
            g_new = G(X)
            y, g = cocol.tracker_update(W @ y, g_new, g), g_new
            out.append(X)
    elif alg == "dinno":
        dual = torch.zeros_like(X)
        for k in range(ROUNDS):
            _, A = mixing(kind, k)
            rho, degree, heard = dinno.penalty(opts["rho"], opts["rho_scaling"], k), A.sum(1, keepdim=True), A @ X
            dual = dinno.dual_update(dual, rho, degree, X, heard)
            pull = dinno.midpoints(degree, X, heard)
            Z = X.clone()
            for _ in range(opts["local_steps"]):
                Z = Z - LR * dinno.local_direction(G(Z), Z, dual, rho, degree, pull)
            X = Z
            out.append(X)
    elif alg == "dsgt":
        y = g = G(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            if k > 0:
                g_new = G(X)
                y, g = W @ dsgt.tracker_message(y, g_new, g), g_new
            X = W @ dsgt.descent(X, y, LR)
            out.append(X)
    elif alg == "kgt":
        step, c = opts["local_steps"] * LR, torch.zeros_like(X)
        for k in range(ROUNDS):
            W, _ = mixing(kind, k)
            Z = X.clone()
            for _ in range(opts["local_steps"]):
                Z = Z - LR * kgt.corrected_gradient(G(Z), c)
            Y = kgt.average_corrected_gradient(X, Z, step)
            c = kgt.correction_update(c, Y, W @ Y)
            X = W @ kgt.parameter_message(X, Y, step, opts["outer_lr"])
            out.append(X)
    return torch.stack(out)


@pytest.mark.parametrize("kind", ["ring", "random-varying"])
@pytest.mark.parametrize("alg", ["cocol", "dinno", "dsgt", "kgt"])
def test_functional_cores_are_the_equations(alg, kind):
    problem = LeastSquares.random(N)
    hp = {k: v for k, v in CASES[alg].items() if k != "inner"}
    expected = reference(alg, problem, kind, hp)
    got = functional_core(alg, problem, kind, hp)
    assert torch.allclose(got, expected, atol=1e-12, rtol=1e-10), (alg, (got - expected).abs().max())
    assert (expected[-1] - expected[0]).abs().max() > 1e-3


def _cocol_modes(rank, n):
    base = {"algorithm": "cocol", "lr": LR, "rounds": ROUNDS, "topology": "ring"}
    reuse = least_squares_run(rank, n, {**base, "options": {"local_steps": 2}})
    fresh = least_squares_run(rank, n, {**base, "options": {"local_steps": 2, "tracking_gradient": "fresh"},
                                        "closure": True})
    return reuse, fresh


def test_cocol_gradient_reuse_matches_fresh_mode_with_deterministic_gradients():
    """With full-batch gradients ∇Lᵢ(θᵏ⁺¹) is the same whichever evaluation provides it: the two modes
    walk the same path (Adam inner, reset every round), reuse with T instead of T + 1 gradients per round."""
    results = run_group(_cocol_modes, 3)
    for reuse, fresh in results:
        for a, b in zip(reuse["snapshots"], fresh["snapshots"]):
            assert torch.allclose(a, b, atol=1e-12, rtol=0)
        assert reuse["stats"]["gradient_evaluations"] == 2 * ROUNDS
        # fresh: one closure gradient to start (g⁰), then T + 1 per round; step(closure) also calls it first
        assert fresh["stats"]["gradient_evaluations"] == 1 + 3 * ROUNDS
        assert reuse["stats"]["gradients_per_round"] == 2 and fresh["stats"]["gradients_per_round"] == 3
