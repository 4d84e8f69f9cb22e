"""Robot programs the multi-process tests run (each executes inside one gloo rank)."""
from __future__ import annotations

import torch

import cocol_dist as cd
from cocol_dist.quadratic import LeastSquares


def make_topology(kind, n, seed=0):
    """The library's topology of that name (``cd.topology.TOPOLOGIES``), so the tests use what users get."""
    return cd.topology.from_name(kind, n, seed)


def least_squares_run(rank, n, cfg):
    """Full-gradient least squares; returns per-round snapshots of θ (and chosen algorithm state).

    cfg: algorithm, topology, rounds, lr, options (dict of optimizer kwargs), snapshot_state (names),
    problem (kwargs of LeastSquares.random), resume (state to load), stop_after (steps)."""
    problem = LeastSquares.random(n, **cfg.get("problem", {}))
    theta = torch.nn.Parameter(torch.zeros(problem.dim, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm=cfg["algorithm"],
                                    topology=make_topology(cfg.get("topology", "ring"), n),
                                    lr=cfg["lr"], **cfg.get("options", {}))
    if "resume" in cfg:
        theta.data.copy_(cfg["resume"]["theta"])
        opt.load_state_dict(cfg["resume"]["optimizer"])

    def closure():
        opt.zero_grad()
        loss = problem.loss(rank, theta)
        loss.backward()
        return loss

    snapshots, states, bytes_per_round = [], [], []
    steps = cfg.get("stop_after")
    while opt.round < cfg["rounds"] and (steps is None or opt.steps < steps):
        closure()
        opt.step(closure if cfg.get("closure") else None)
        if cfg.get("snapshot_every_step") or opt.round_completed:
            snapshots.append(theta.detach().clone())
            states.append({k: _get(opt.algorithm, k) for k in cfg.get("snapshot_state", ())})
            bytes_per_round.append(opt.stats()["bytes_sent"])
    return {"theta": theta.detach().clone(), "snapshots": snapshots, "states": states,
            "bytes": bytes_per_round, "stats": opt.stats(), "optimizer": opt.state_dict(),
            "optimum": problem.optimum(), "neighbors": [opt.planner.plan(r).neighbors for r in range(opt.round)]}


def _get(obj, name):
    v = getattr(obj, name)
    return None if v is None else v.clone()
