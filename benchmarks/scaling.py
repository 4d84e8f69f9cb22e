"""Scaling to 100 robots (paper Table I): bandwidth to a target accuracy for N = 10, 20, 50, 100.

    python benchmarks/scaling.py                                    # N = 10 20 50 100, target 0.93
    python benchmarks/scaling.py --robots 10 20 --gloo-up-to 20     # also through real gloo processes
    python benchmarks/scaling.py --compression paper                # the paper's 16-bit QSGD messages
                                                                    # (writes scaling-paper.md)

Setup as in the paper: one random geometric graph per N with algebraic connectivity 1 ± 0.01 (computed
exactly), shared by all algorithms; "at most two classes per robot" split (labels sorted, equal
contiguous chunks); paper-codebase hyperparameters; each run stops at the first evaluation (every 20
rounds) whose mean validation accuracy reaches the target, or after --max-rounds. Runs use the
simulated network (same algorithms and byte accounting as gloo); `--gloo-up-to N` repeats the smaller
teams as real gloo process groups. Writes docs/results/scaling.md; re-running skips finished runs.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist import report  # noqa: E402
from jobs import finished, portable, read_done, run_job, wall_seconds  # noqa: E402

ALGORITHMS = ["cocol", "dinno", "kgt", "dsgt"]
# Table I of the paper: GB to 95 % accuracy (full 60k MNIST, 16-bit quantized messages)
PAPER_GB = {"cocol": {10: 1.05, 20: 2.36, 50: 9.55, 100: 18.87},
            "dinno": {10: 1.16, 20: 3.50, 50: 13.72, 100: 40.27},
            "kgt": {10: 4.08, 100: 124.80},
            "dsgt": {10: 7.55, 100: 234.36}}


def command(alg, n, backend, args, out):
    base = ["examples/mnist.py", "--algorithm", alg, "--topology", "random", "--split", "two-classes",
            "--rounds", str(args.max_rounds), "--eval-every", "20", "--seed", str(args.seed),
            "--stop-at", str(args.target), "--no-progress", "--out", out]
    if args.data_dir:
        base += ["--data-dir", args.data_dir]
    if args.compression != "none":
        base += ["--compression", args.compression]
    if backend == "sim":
        return [sys.executable] + base + ["--backend", "sim", "--robots", str(n)]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n)] + base


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[10, 20, 50, 100])
    ap.add_argument("--algorithms", nargs="+", default=ALGORITHMS)
    ap.add_argument("--target", type=float, default=0.93,
                    help="mean validation accuracy to reach (offline 10k data: 0.93; full MNIST: 0.95)")
    ap.add_argument("--max-rounds", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--gloo-up-to", type=int, default=0, help="also run teams up to this size as gloo processes")
    ap.add_argument("--data-dir", default=None)
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "scaling"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--report-only", action="store_true", help="rewrite scaling.md from the finished runs")
    ap.add_argument("--compression", default="none",
                    help="message compression of every run (e.g. paper: the reference's 16-bit QSGD); runs and "
                         "page get the spec as a suffix")
    args = ap.parse_args()
    if args.compression != "none":
        tag = args.compression.replace(":", "")
        args.runs, args.page = args.runs + "-" + tag, f"scaling-{tag}.md"
    else:
        args.page = "scaling.md"
    if args.report_only:
        write_markdown(args)
        return

    env = dict(os.environ, OMP_NUM_THREADS="1")
    jobs = [(alg, n, "sim") for n in args.robots for alg in args.algorithms]
    jobs += [(alg, n, "gloo") for n in args.robots if n <= args.gloo_up_to for alg in args.algorithms]
    for alg, n, backend in jobs:
        out = os.path.join(args.runs, f"{backend}-n{n}-{alg}")
        if finished(out, settings(args), unrecorded=True):  # the early runs recorded no settings
            continue
        run_job(command(alg, n, backend, args, out), out, settings(args), ROOT, env, log=False)
        write_markdown(args)  # keep the page current as runs finish
    write_markdown(args)


def settings(args) -> dict:
    out = {"target": args.target, "max_rounds": args.max_rounds, "seed": args.seed, "data_dir": args.data_dir}
    if args.compression != "none":
        out["compression"] = args.compression
    return out


def result(path, target):
    run = report.load_run(path)
    hit = next((r for r in run.rows if r["accuracy_mean"] >= target), None)
    return run, hit


def write_markdown(args):
    lines, graphs, wall, hits = [], {}, {}, {}
    for backend in ("sim", "gloo"):
        for n in args.robots:
            for alg in args.algorithms:
                path = os.path.join(args.runs, f"{backend}-n{n}-{alg}")
                if read_done(path) is None:
                    continue
                run, hit = result(path, args.target)
                graphs[n] = run.config["graph"]
                wall[(backend, n, alg)] = wall_seconds(path)
                last = run.rows[-1]
                paper = PAPER_GB.get(alg, {}).get(n)
                hits[(backend, n, alg)] = hit
                lines.append(
                    f"| {n} | {alg} | {backend} | "
                    f"{'%.2f' % (hit['bytes'] / 1e9) if hit else 'never'} | {hit['round'] if hit else 'never'} | "
                    f"{last['accuracy_mean']:.4f} (round {last['round']}) | "
                    f"{'%.2f' % paper if paper is not None else '–'} | {wall[(backend, n, alg)]:.0f} |")
    missing = [f"{alg} at N = {n}" for n in args.robots for alg in args.algorithms
               if read_done(os.path.join(args.runs, f"sim-n{n}-{alg}")) is None]
    not_run = f"\n\nNot run (yet): {', '.join(missing)}." if missing else ""
    graph_lines = "\n".join(
        f"| {n} | {g['algebraic_connectivity']:.4f} | {len(g['edges'])} | {2 * len(g['edges']) / n:.1f} |"
        for n, g in sorted(graphs.items()))
    cfg = None
    for n in args.robots:
        for alg in args.algorithms:
            p = os.path.join(args.runs, f"sim-n{n}-{alg}", "config.json")
            if os.path.exists(p):
                cfg = json.load(open(p))
                break
        if cfg:
            break
    source = portable(cfg["data"]["source"], ROOT) if cfg else "(no run finished yet)"
    cmd = "python benchmarks/scaling.py " + " ".join(
        [f"--robots {' '.join(map(str, args.robots))}", f"--algorithms {' '.join(args.algorithms)}",
         f"--target {args.target}", f"--max-rounds {args.max_rounds}", f"--seed {args.seed}"]
        + ([f"--gloo-up-to {args.gloo_up_to}"] if args.gloo_up_to else [])
        + ([f"--data-dir {args.data_dir}"] if args.data_dir else [])
        + ([f"--compression {args.compression}"] if args.compression != "none" else []))
    messages = ("float32 messages without quantization" if args.compression == "none" else
                f"messages compressed with `{args.compression}`"
                + (" (the reference's 16-bit QSGD: 65535 levels and a sign, 17 bits an entry on the wire, one "
                   "norm per vector or tensor, no error feedback; the paper counted 16 bits an entry)"
                   if args.compression == "paper" else ""))
    bits_note = (" — the paper also used 16-bit messages (half our bytes per entry)" if args.compression == "none"
                 else "")
    versus = []
    for n in args.robots:
        c, d = hits.get(("sim", n, "cocol")), hits.get(("sim", n, "dinno"))
        if c and d:
            versus.append(f"| {n} | {c['round']} | {d['round']} | {c['round'] / d['round']:.2f} | "
                          f"{c['bytes'] / d['bytes']:.2f} |")
    text = f"""# Scaling: bandwidth to {args.target:.0%} mean accuracy for N robots (paper Table I)

Produced by `{cmd}` on {psutil.cpu_count()} CPU cores ({platform.machine()}), {time.strftime('%Y-%m-%d')}.
Data: {source}. Split "two-classes" (labels sorted, N equal contiguous chunks: at most two classes per
robot, three for a few robots at N = 10 on this data). Hyperparameters: the paper codebase's (MNIST,
experiment-spec §3.4/§3.6), {messages}, 48-byte header per message.

**Threshold.** The paper reports 95 % on the full 60k/10k MNIST. With only the offline 10k test set (8,333
training images, 1,667 for validation) we use {args.target:.0%} for every algorithm: a level the
methods can reach within the round budget on this smaller training set (see the final accuracies
below and mnist.md), while the differences between them remain visible. Our figures are
therefore not comparable to the paper's in absolute value{bits_note} — only the ordering and the growth with
N are.

**Bandwidth** = algorithm traffic summed over all robots (headers included) up to the first evaluation
(every 20 rounds) at which the mean validation accuracy over robots reached the threshold.

| N | algorithm | backend | GB to target | rounds | final mean accuracy | paper GB (95 %) | wall s |
|---|---|---|---:|---:|---:|---:|---:|
{chr(10).join(lines)}{not_run}

## CoCoL vs DiNNO

CoCoL sends two vectors per round (θ̂ and y), DiNNO one (θ): CoCoL needs fewer bytes exactly when it
reaches the target in fewer than half of DiNNO's rounds.

| N | CoCoL rounds | DiNNO rounds | rounds ratio | bytes ratio |
|---|---:|---:|---:|---:|
{chr(10).join(versus)}

## Graphs actually used (one per N, shared by all algorithms; λ₂ computed exactly, dense eigensolver)

| N | λ₂ | edges | mean degree |
|---|---:|---:|---:|
{graph_lines}
"""
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, args.page), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
