"""Demo: N robots solve a heterogeneous least-squares problem with a decentralized optimizer.

    torchrun --nproc_per_node 5 examples/quadratic.py --algorithm cocol

Prints, every --print-every rounds, the largest distance of any robot to the team optimum θ* and the bytes
rank 0 has sent, then how long the start-up (interpreter, torch import, process group, optimizer) and the
rounds took. With the defaults (5 robots on a ring, lr 0.2, 300 rounds) the tracking methods (cocol, dinno,
dsgt, kgt) and allreduce reach θ* to machine precision (about 1e-15) and dsgd stalls at a biased point.
"""
import time

_STARTED = time.time()  # before the imports, which are most of the start-up (E402 is off for this file)

import argparse
import sys

import psutil
import torch

import cocol_dist as cd
from cocol_dist.quadratic import LeastSquares
from cocol_dist.runner import ArgumentParser, HelpFormatter, launch_rank


def build_parser() -> argparse.ArgumentParser:
    ap = ArgumentParser(prog="quadratic.py", description=__doc__, formatter_class=HelpFormatter)
    ap.add_argument("--algorithm", default="cocol", choices=sorted(cd.ALGORITHMS))
    ap.add_argument("--topology", default="ring", choices=list(cd.topology.TOPOLOGIES),
                    help="; ".join(f"{name}: {text}" for name, text in cd.topology.TOPOLOGIES.items()))
    ap.add_argument("--rounds", type=int, default=300, help="communication rounds")
    ap.add_argument("--lr", type=float, default=0.2,
                    help="step size (gradient steps on ½‖Aᵢθ − bᵢ‖², whose curvature is at most about 3)")
    ap.add_argument("--dim", type=int, default=10, help="entries of θ")
    ap.add_argument("--seed", type=int, default=0, help="seed of the problem (and of the random graphs)")
    ap.add_argument("--print-every", type=int, default=25, help="print the distance to θ* every this many rounds")
    return ap


def check(args) -> None:
    """The flags' own ranges (lr and the topology are checked by the library itself, before any round)."""
    if args.rounds < 0 or args.dim < 1 or args.print_every < 1:
        # --rounds 0 is allowed: benchmarks/wire_bytes.py measures a team's fixed cost with it
        raise SystemExit("error: --rounds must be >= 0, --dim and --print-every >= 1")


def main(argv=None) -> None:
    args = build_parser().parse_args(argv)
    check(args)
    cd.init()
    rank, n = cd.rank(), cd.world_size()
    problem = LeastSquares.random(n, dim=args.dim, seed=args.seed)
    theta_star = problem.optimum()
    theta = torch.nn.Parameter(torch.zeros(problem.dim, dtype=torch.float64))
    topology = cd.topology.from_name(args.topology, n, args.seed)
    extra = {"inner": "sgd"} if args.algorithm in ("cocol", "dinno", "allreduce") else {}
    opt = cd.DecentralizedOptimizer([theta], algorithm=args.algorithm, topology=topology, lr=args.lr, **extra)

    started = psutil.Process().create_time()
    ready = time.time()
    if rank == 0:
        print(f"{n} robots, {args.algorithm} on {args.topology}, d = {problem.dim}, "
              f"{opt.stats()['header_bytes_per_message']}-byte header per message", flush=True)
    distance = None
    while opt.round < args.rounds:
        opt.zero_grad()
        problem.loss(rank, theta).backward()
        opt.step()
        if opt.round_completed and (opt.round % args.print_every == 0 or opt.round == args.rounds):
            distances = opt.gather(torch.linalg.norm(theta.detach() - theta_star).reshape(1))
            if rank == 0:
                distance = max(float(d) for d in distances)
                print(f"round {opt.round:4d}  max ‖θᵢ − θ*‖ = {distance:.3e}  "
                      f"bytes sent by rank 0 = {opt.stats()['bytes_sent']:,}", flush=True)
    if rank == 0:
        print(f"start-up {ready - started:.1f} s (of which {_STARTED - started:.1f} s before the script's first "
              f"line, {ready - _STARTED:.1f} s imports, process group and optimizer); {args.rounds} rounds in "
              f"{time.time() - ready:.1f} s", flush=True)
    cd.shutdown()


if __name__ == "__main__":
    try:
        main()
    except SystemExit as exc:  # bad flags: one line from rank 0, exit code 2 on every robot
        if isinstance(exc.code, str):
            if launch_rank() == 0:
                print(exc.code, file=sys.stderr, flush=True)
            raise SystemExit(2) from None
        raise
    except (ValueError, TypeError) as exc:  # the library's own argument errors (lr, topology size, ...)
        if launch_rank() == 0:
            print(f"error: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(2) from None
    except (cd.CommunicationError, FloatingPointError) as exc:  # a fault during the rounds, on the robot it hit
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
