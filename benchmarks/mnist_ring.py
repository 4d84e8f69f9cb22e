"""MNIST on a ring of 10 robots, one digit class each: all algorithms + centralized, same seed.

    python benchmarks/mnist_ring.py                      # the paper's 2000 rounds (about 20 min, 2 cores)
    python benchmarks/mnist_ring.py --rounds 200 --runs /tmp/mnist_quick --out /tmp/mnist_quick/docs

Runs every algorithm as its own torchrun job (10 gloo processes), the centralized reference as one
process, and CoCoL's reference fresh-gradient mode beside the default gradient-reuse mode; then writes
docs/results/mnist.md with the threshold table, plots and the exact commands.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist import report  # noqa: E402

ALGORITHMS = ["cocol", "dinno", "dsgt", "kgt", "dsgd"]
THRESHOLDS = [0.85, 0.90, 0.93]  # mean validation accuracy; the offline 10k data caps what is reachable


def commands(rounds, seed, runs_dir, data_dir):
    runs_dir = os.path.relpath(runs_dir, ROOT)  # jobs run from the checkout: pages quote paths a reader can use
    common = ["examples/mnist.py", "--rounds", str(rounds), "--seed", str(seed), "--topology", "ring",
              "--split", "one-class", "--no-progress"] + (["--data-dir", data_dir] if data_dir else [])
    torchrun = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "10"]
    jobs = {alg: torchrun + common + ["--algorithm", alg, "--out", os.path.join(runs_dir, alg)]
            for alg in ALGORITHMS}
    jobs["cocol-fresh"] = torchrun + common + ["--algorithm", "cocol", "--tracking-gradient", "fresh",
                                               "--label", "cocol (fresh gradient)",
                                               "--out", os.path.join(runs_dir, "cocol-fresh")]
    jobs["centralized"] = [sys.executable] + common + ["--algorithm", "centralized",
                                                       "--out", os.path.join(runs_dir, "centralized")]
    return jobs


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rounds", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--data-dir", default=None, help="MNIST files (default: the example's own lookup)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "mnist_ring"), help="where the run dirs go")
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"), help="where mnist.md and plots go")
    ap.add_argument("--only", nargs="*", help="run only these jobs (others must already exist)")
    ap.add_argument("--report-only", action="store_true", help="rewrite the page from existing runs")
    args = ap.parse_args()

    jobs = commands(args.rounds, args.seed, args.runs, args.data_dir)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    timings = {}
    for name, cmd in jobs.items():
        if args.report_only or (args.only and name not in args.only):
            continue
        log = os.path.join(jobs[name][jobs[name].index("--out") + 1], "log.jsonl")
        if os.path.exists(log):
            os.remove(log)
        print(f"== {name}: {shlex.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        subprocess.run(cmd, cwd=ROOT, env=env, check=True)
        timings[name] = time.perf_counter() - t0

    figures = os.path.join(args.out, "mnist")
    os.makedirs(figures, exist_ok=True)
    main_runs = [os.path.join(args.runs, n) for n in ALGORITHMS + ["centralized"]]
    report.report(main_runs, figures, metrics=["accuracy", "loss"], thresholds=THRESHOLDS)
    modes = [os.path.join(args.runs, n) for n in ("cocol", "cocol-fresh")]
    report.plot_metric(modes, "accuracy", x="round", out_png=os.path.join(figures, "cocol_modes_vs_rounds.png"),
                       title="CoCoL: gradient reuse vs fresh gradient")
    report.plot_metric(modes, "accuracy", x="gradient_evaluations",
                       out_png=os.path.join(figures, "cocol_modes_vs_gradients.png"),
                       title="CoCoL: accuracy vs gradient evaluations per robot")
    modes_table = report.markdown_table(modes, "accuracy", THRESHOLDS)
    table = report.markdown_table(main_runs, "accuracy", THRESHOLDS)
    rows = {os.path.basename(p): report.load_run(p).rows[-1] for p in main_runs + modes[1:]}
    config = json.load(open(os.path.join(args.runs, "cocol", "config.json")))
    findings = compare([os.path.join(args.runs, n) for n in ALGORITHMS + ["cocol-fresh"]])
    write_markdown(args, jobs, timings, table, modes_table, rows, config, findings)


def compare(paths):
    """Sentences computed from the runs: who needs the fewest bytes to each threshold, CoCoL vs DiNNO,
    and the gradient work behind each run."""
    runs = {os.path.basename(p): report.load_run(p) for p in paths}
    table = {r["run"]: r for r in report.threshold_table(list(runs.values()), "accuracy", THRESHOLDS)}
    names = {os.path.basename(p): run.label for p, run in zip(paths, runs.values())}
    out = []
    for i, thr in enumerate(THRESHOLDS):
        reached = sorted((t["thresholds"][i]["mb"], n) for n, t in table.items()
                         if t["thresholds"][i]["mb"] is not None and n != names["cocol-fresh"])
        if not reached:
            continue
        order = ", ".join(f"{n} {mb:,.0f} MB" for mb, n in reached)
        line = f"- To {thr:.0%}: {order}"
        c, d = (table[names[k]]["thresholds"][i]["mb"] for k in ("cocol", "dinno"))
        if c is not None and d is not None:
            line += f"; CoCoL needs {c / d:.2f}× DiNNO's bytes"
        out.append(line + ".")
    grads = {k: run.rows[-1]["gradient_evaluations"] / max(1, run.rows[-1]["round"]) for k, run in runs.items()}
    out.append("- Gradient evaluations per robot and round: " +
               ", ".join(f"{names[k]} {g:.1f}" for k, g in grads.items()) +
               f" (K-GT computes {grads['kgt'] / grads['cocol']:.1f}× CoCoL's gradients per byte sent).")
    return "\n".join(out)


def write_markdown(args, jobs, timings, table, modes_table, rows, config, findings):
    final = "\n".join(
        f"| {name} | {r['accuracy_mean']:.4f} | {r['accuracy_min']:.4f} | {r['loss_mean']:.4f} | "
        f"{r['bytes'] / 1e6:,.0f} | {r['gradient_evaluations']} | {r['consensus_error']:.3g} | "
        f"{r['wall_time']:.0f} |"
        for name, r in rows.items())
    cmds = "\n".join(f"    {shlex.join(c).replace(sys.executable, 'python')}" for c in jobs.values())
    text = f"""# MNIST, 10 robots on a ring, one digit class per robot

Produced by `python benchmarks/mnist_ring.py --rounds {args.rounds} --seed {args.seed}`
on {psutil.cpu_count(logical=True)} CPU cores ({platform.processor() or platform.machine()}), torch
{config['versions']['torch']}, {time.strftime('%Y-%m-%d')}.

**Data:** {config['data']['source']}. Every robot holds one digit class of the training part
(split `one-class`), all robots evaluate on the same validation part. Paper figures use the full
60k/10k MNIST; with only the 10k test set the absolute accuracies are lower and not comparable to the
paper's 98.5 % centralized line. Model: the paper's CNN ({config['parameters']:,} float32 parameters).
Graph: ring, λ₂ = {config['graph']['algebraic_connectivity']:.3f}. Hyperparameters: the paper
codebase's (experiment-spec §3.4), no quantization (messages are float32, the paper's runs used 16-bit QSGD).
Centralized: one process, Adam with the same schedule, one step per round on a pooled batch of 640.

Bytes are the algorithm traffic summed over all 10 robots, headers included, from the per-rank counters.

## Rounds and megabytes to reach a mean validation accuracy

{table}

## Findings (computed from the runs above)

{findings}

## Final state (after round {args.rounds})

| run | mean acc | min acc | mean NLL | MB (all robots) | gradients / robot | consensus error | wall s |
|---|---|---|---|---|---|---|---|
{final}

![accuracy vs rounds](mnist/accuracy_vs_rounds.png)
![accuracy vs bandwidth](mnist/accuracy_vs_bytes.png)
![loss vs rounds](mnist/loss_vs_rounds.png)
![loss vs bandwidth](mnist/loss_vs_bytes.png)

## CoCoL: gradient reuse (default) vs the reference's fresh gradient

Reuse takes the tracking gradient ∇Lᵢ(θᵢᵏ⁺¹) from the first local step of the next round
(T = 2 gradients per round); fresh draws it on its own minibatch (T + 1 = 3).

{modes_table}

![modes vs rounds](mnist/cocol_modes_vs_rounds.png)
![modes vs gradient evaluations](mnist/cocol_modes_vs_gradients.png)

## Commands

{cmds}

Job wall times (s, including process start): {json.dumps({k: round(v) for k, v in timings.items()})}
"""
    with open(os.path.join(args.out, "mnist.md"), "w") as f:
        f.write(text)
    print(f"wrote {os.path.join(args.out, 'mnist.md')}")


if __name__ == "__main__":
    main()
