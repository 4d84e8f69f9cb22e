"""Accuracy under unreliable links: every edge fails independently with probability p in every round.

    python benchmarks/link_failure.py                     # p = 0, 0.2, 0.4, 0.6; CoCoL and DiNNO; 400 rounds
    python benchmarks/link_failure.py --p 0 0.5 --rounds 100

10 robots on the random geometric graph with λ₂ = 1 ± 0.01, "two-classes" split, paper-codebase
hyperparameters, simulated network (same algorithms and byte accounting as gloo). The surviving graph
of each round is drawn from (seed, round) on every robot; Metropolis weights are recomputed on it.
Writes docs/results/link_failure.md; re-running skips finished runs (a `done` file with the same settings).
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist import report  # noqa: E402
from jobs import run_job  # noqa: E402


def settings(args) -> dict:
    """What a run depends on beyond its directory's name (algorithm and p)."""
    return {"robots": args.robots, "rounds": args.rounds, "seed": args.seed}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--p", type=float, nargs="+", default=[0.0, 0.2, 0.4, 0.6])
    ap.add_argument("--algorithms", nargs="+", default=["cocol", "dinno"])
    ap.add_argument("--robots", type=int, default=10)
    ap.add_argument("--rounds", type=int, default=400)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "link_failure"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    args = ap.parse_args()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    paths = {}
    for alg in args.algorithms:
        for p in args.p:
            out = os.path.join(args.runs, f"{alg}-p{p:g}")
            paths[(alg, p)] = out
            cmd = [sys.executable, "examples/mnist.py", "--backend", "sim", "--robots", str(args.robots),
                   "--algorithm", alg, "--topology", "random", "--split", "two-classes", "--rounds", str(args.rounds),
                   "--eval-every", "20", "--seed", str(args.seed), "--link-failure", str(p), "--no-progress",
                   "--label", f"{alg} p={p:g}", "--out", out]
            run_job(cmd, out, settings(args), ROOT, env, log=False)  # skipped if it finished with these settings
    figures = os.path.join(args.out, "link_failure")
    os.makedirs(figures, exist_ok=True)
    for alg in args.algorithms:
        report.plot_metric([paths[(alg, p)] for p in args.p], "accuracy", x="round",
                           out_png=os.path.join(figures, f"{alg}_accuracy_vs_rounds.png"),
                           title=f"{alg}: accuracy under link failures")
    lines, half = [], args.rounds // 2
    for alg in args.algorithms:
        for p in args.p:
            rows = report.load_run(paths[(alg, p)]).rows
            mid = next(r for r in rows if r["round"] >= args.rounds // 2)
            half = mid["round"]  # the first evaluation at or after the middle of the run
            last = rows[-1]
            lines.append(f"| {alg} | {p:g} | {mid['accuracy_mean']:.4f} | {last['accuracy_mean']:.4f} | "
                         f"{last['accuracy_min']:.4f} | {last['consensus_error']:.3g} | {last['bytes'] / 1e9:.2f} |")
    pictures = "\n".join(f"![{alg}](link_failure/{alg}_accuracy_vs_rounds.png)" for alg in args.algorithms)
    text = f"""# Accuracy under unreliable links

Produced by `python benchmarks/link_failure.py --p {' '.join(f'{p:g}' for p in args.p)} --rounds {args.rounds}
--robots {args.robots} --seed {args.seed}` on {psutil.cpu_count()} CPU cores ({platform.machine()}),
{time.strftime('%Y-%m-%d')}. Data: the example's MNIST lookup (offline here: the 10k test set split 8,333 /
1,667). {args.robots} robots, random geometric graph with λ₂ = 1 ± 0.01, "two-classes" split, simulated
network. Each edge fails independently with probability p in every round (`--link-failure p`); a failed
link carries nothing, so bytes fall with p; rounds may be disconnected.

| algorithm | p | mean accuracy, round {half} | mean accuracy, round {args.rounds} | min accuracy \
| consensus error | GB (all robots) |
|---|---:|---:|---:|---:|---:|---:|
{chr(10).join(lines)}

{pictures}
"""
    with open(os.path.join(args.out, "link_failure.md"), "w") as f:
        f.write(text)
    print("wrote", os.path.join(args.out, "link_failure.md"))


if __name__ == "__main__":
    main()
