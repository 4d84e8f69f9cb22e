"""Demo: N robots solve a heterogeneous least-squares problem with a decentralized optimizer.

    torchrun --nproc_per_node 5 examples/quadratic.py --algorithm cocol

Prints, per round, the largest distance of any robot to the team optimum θ* and the bytes sent.
"""
import argparse

import torch

import cocol_dist as cd
from cocol_dist.quadratic import LeastSquares



def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algorithm", default="cocol", choices=sorted(cd.ALGORITHMS))
    ap.add_argument("--topology", default="ring", choices=["ring", "complete", "random"],
                    help="ring, complete, or a random geometric graph (λ₂ = 1 ± 0.01) resampled every round")
    ap.add_argument("--rounds", type=int, default=60)
    ap.add_argument("--lr", type=float, default=0.05)
    ap.add_argument("--dim", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--print-every", type=int, default=5)
    args = ap.parse_args()

    cd.init()
    rank, n = cd.rank(), cd.world_size()
    problem = LeastSquares.random(n, dim=args.dim, seed=args.seed)
    theta_star = problem.optimum()
    theta = torch.nn.Parameter(torch.zeros(problem.dim, dtype=torch.float64))
    topology = {"ring": lambda: cd.topology.ring(n), "complete": lambda: cd.topology.complete(n),
                "random": lambda: cd.topology.random_geometric_schedule(n, fiedler=1.0, tol=0.01, seed=args.seed)
                }[args.topology]()
    extra = {"inner": "sgd"} if args.algorithm in ("cocol", "dinno", "allreduce") else {}
    opt = cd.DecentralizedOptimizer([theta], algorithm=args.algorithm, topology=topology, lr=args.lr, **extra)

    if rank == 0:
        print(f"{n} robots, {args.algorithm} on {args.topology}, d = {problem.dim}, "
              f"{opt.stats()['header_bytes_per_message']}-byte header per message")
    while opt.round < args.rounds:
        opt.zero_grad()
        problem.loss(rank, theta).backward()
        opt.step()
        if opt.round_completed and (opt.round % args.print_every == 0 or opt.round == args.rounds):
            distances = opt.gather(torch.linalg.norm(theta.detach() - theta_star).reshape(1))
            if rank == 0:
                s = opt.stats()
                print(f"round {opt.round:4d}  max ‖θᵢ − θ*‖ = {max(float(d) for d in distances):.3e}  "
                      f"bytes sent by rank 0 = {s['bytes_sent']:,}")
    cd.shutdown()


if __name__ == "__main__":
    main()
