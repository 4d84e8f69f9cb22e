"""CoCoL the way the paper's codebase runs it: every robot a separate model in one process, a Python loop
over robots for the local steps, a new Adam per robot per round, and mixing parameter tensor by
parameter tensor over each robot's neighbours. The baseline of benchmarks/runtime.py (not a library path).

    python benchmarks/paper_style_loop.py --robots 10 --rounds 30
"""
from __future__ import annotations

import argparse
import copy
import json
import time

import torch
import torch.nn.functional as F

from cocol_dist import topology
from cocol_dist.data import mnist as data
from cocol_dist.tasks.mnist import Batches, MNISTConvNet, resolve_dataset


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--local-steps", type=int, default=2)
    ap.add_argument("--mu", type=float, default=0.1)
    ap.add_argument("--lr", type=float, default=5e-3)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.manual_seed(args.seed)
    n = args.robots
    cfg = {"data_dir": None, "no_download": True, "download": False, "seed": args.seed}
    ds, _ = resolve_dataset(cfg, 0)
    shards = data.make_split("two-classes", ds.train_labels.numpy(), n)
    batches = [Batches(data.normalize(ds.train_images[s]), ds.train_labels[s], 64, args.seed * 1000 + i + 1)
               for i, s in enumerate(shards)]
    W = torch.tensor(topology.metropolis_weights(topology.ring(n)), dtype=torch.float32)
    base = MNISTConvNet()
    models = [copy.deepcopy(base) for _ in range(n)]

    def grad(i, model):
        x, y = batches[i].next()
        model.zero_grad()
        F.nll_loss(model(x), y).backward()
        return [p.grad.detach().clone() for p in model.parameters()]

    g = [grad(i, m) for i, m in enumerate(models)]
    y = [[t.clone() for t in gi] for gi in g]
    start = time.perf_counter()
    for _ in range(args.rounds):
        hat = []
        for i, model in enumerate(models):  # local solves, one robot after another
            anchor = [p.detach().clone() for p in model.parameters()]
            opt = torch.optim.Adam(model.parameters(), lr=args.lr)
            for _ in range(args.local_steps):
                x, t = batches[i].next()
                opt.zero_grad()
                F.nll_loss(model(x), t).backward()
                with torch.no_grad():
                    for p, a, yi, gi in zip(model.parameters(), anchor, y[i], g[i]):
                        p.grad += yi - gi + args.mu * (p - a)
                opt.step()
            hat.append([p.detach().clone() for p in model.parameters()])
        old_y = [[t.clone() for t in yi] for yi in y]
        for i, model in enumerate(models):  # mixing, per parameter tensor, over neighbours
            with torch.no_grad():
                for k, p in enumerate(model.parameters()):
                    p.copy_(sum(W[i, j] * hat[j][k] for j in range(n) if W[i, j] != 0))
            g_new = grad(i, model)
            y[i] = [sum(W[i, j] * old_y[j][k] for j in range(n) if W[i, j] != 0) + g_new[k] - g[i][k]
                    for k in range(len(g_new))]
            g[i] = g_new
    elapsed = time.perf_counter() - start
    print(json.dumps({"robots": n, "rounds": args.rounds, "seconds_per_round": elapsed / args.rounds}))


if __name__ == "__main__":
    main()
