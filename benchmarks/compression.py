"""Compressed messages on MNIST: 10 robots on a ring, one digit class each, every algorithm × compressor.

    python benchmarks/compression.py                              # the full sweep (hours on 2 cores)
    python benchmarks/compression.py --algorithms cocol --seeds 0 --jobs 2
    python benchmarks/compression.py --report-only                # rewrite the page from finished runs

Every run uses the simulated network (the same algorithms, compressors and byte accounting as gloo: a
test shows both walk identical trajectories) for --rounds rounds, evaluated every --eval-every. Runs are
resumable: a finished run (its `done` file, with the settings it ran with) is skipped. Jobs go in the
order seed, algorithm, compressor, so an interrupted sweep still covers every compressor of the first
seeds. Writes docs/results/compression.md and its plots.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import sys
from concurrent.futures import ThreadPoolExecutor

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from jobs import finished, run_job  # noqa: E402

ALGORITHMS = ["cocol", "dinno", "dsgt", "kgt"]
COMPRESSORS = ["none", "fp16", "paper", "qsgd:8", "qsgd:4", "qsgd:2", "topk:0.1", "topk:0.03", "topk:0.01",
               "randk:0.1", "sign"]
THRESHOLDS = [0.90, 0.93, 0.95]


def run_dir(runs, alg, spec, seed):
    return os.path.join(runs, f"{alg}-{spec.replace(':', '')}-s{seed}")


def command(alg, spec, seed, args, out):
    cmd = [sys.executable, "examples/mnist.py", "--backend", "sim", "--robots", "10", "--topology", "ring",
           "--split", "one-class", "--algorithm", alg, "--rounds", str(args.rounds), "--eval-every",
           str(args.eval_every), "--seed", str(seed), "--threads", "1", "--no-progress", "--out", out,
           "--label", f"{alg} {spec}"]
    if spec != "none":
        cmd += ["--compression", spec]
    if args.data_dir:
        cmd += ["--data-dir", args.data_dir]
    return cmd


def load(path):
    rows = [json.loads(line) for line in open(os.path.join(path, "log.jsonl"))]
    return rows


def first_reaching(rows, threshold):
    for r in rows:
        if r["accuracy_mean"] >= threshold:
            return r
    return None


def summarize(values):
    if not values:
        return "–"
    mean = sum(values) / len(values)
    return f"{mean:,.1f}" if len(values) == 1 else f"{mean:,.1f} [{min(values):,.1f}–{max(values):,.1f}]"


def report(args, done):
    lines = []
    cores = psutil.cpu_count()
    lines += ["# Compressed messages: MNIST, 10 robots on a ring, one class each", "",
              (f"Produced by {args.produced_by}" if args.produced_by else
               f"Produced by `python benchmarks/compression.py {shlex.join(args.argv)}`".replace(" `", "`")),
              f"on {cores} CPU cores ({platform.machine()}), simulated network (the same code and byte "
              "accounting as gloo).", "",
              f"**Data:** the 10k MNIST test set in `../shared/data/mnist` (offline), split 8333 train / 1667 "
              f"validation by seed; robot i holds digit i. Model: the paper's CNN (28,440 float32 parameters). "
              f"{args.rounds} rounds, evaluated every {args.eval_every}; the paper codebase's hyperparameters "
              "(docs/results/mnist.md). MB = algorithm bytes on the wire summed over the 10 robots, headers "
              "included; ratio = the same messages uncompressed / on the wire. Error feedback is on for every "
              "lossy compressor except `paper` (the reference's quantizer, run as the paper ran it, without), "
              "with each compressor's default consensus step (docs/algorithms.md).", "",
              "Each cell is the mean over the seeds that got there, [min–max] over seeds, and k/n seeds.", ""]
    header = "| algorithm | compression | seeds | final mean acc | ratio | " + " | ".join(
        f"MB to {t:.0%}" for t in THRESHOLDS) + " |"
    lines += [header, "|" + "---|" * (5 + len(THRESHOLDS))]
    table = {}
    for alg in args.algorithms:
        for spec in args.compressors:
            runs = [load(p) for (a, s, _), p in done.items() if a == alg and s == spec]
            if not runs:
                continue
            final = [r[-1]["accuracy_mean"] for r in runs]
            ratio = [r[-1]["uncompressed_bytes"] / r[-1]["bytes"] for r in runs if r[-1]["bytes"]]
            cells = []
            for t in THRESHOLDS:
                hits = [first_reaching(r, t) for r in runs]
                mb = [h["bytes"] / 1e6 for h in hits if h is not None]
                cells.append(f"{summarize(mb)} ({len(mb)}/{len(runs)})")
                table[(alg, spec, t)] = mb
            table[(alg, spec, "final")] = final
            lines.append(f"| {alg} | {spec} | {len(runs)} | {summarize([100 * f for f in final])} % | "
                         f"{summarize(ratio)} | " + " | ".join(cells) + " |")
    failed = [(k, p) for k, p in args.failed.items()]
    if failed:
        lines += ["", "Runs without a result, not in the table (a run that stopped with an error diverged; one "
                  "without was interrupted, or was still running when this page was written):", ""]
        for (alg, spec, seed), path in sorted(failed):
            last = open(path + ".txt").read().strip().splitlines()[-1:] if os.path.exists(path + ".txt") else []
            state = "stopped" if last and "error" in last[0].lower() else "unfinished"
            lines.append(f"- {alg} {spec} seed {seed}, {state}: {last[0] if last else 'no output'}")
    lines += ["", "## Against the targets", "",
              "Targets (the compression issue): the best CoCoL setting reaches 93 % with at most 1/16 of "
              "uncompressed CoCoL's bytes and loses at most 0.5 points of final accuracy; DiNNO compressed at "
              "least 7× with the same loss. Accuracy loss = mean over the seeds both settings finished of "
              "(uncompressed − compressed) final mean accuracy; bytes = mean MB to 93 % over the seeds that "
              "reach it. The paper's own threshold is 95 % on the full 60k MNIST (Table I); on the 10k set "
              "used here 95 % is near the ceiling of a 600-round budget, hence 90 and 93 % beside it.", ""]
    finals = {(a, s, seed): load(p)[-1]["accuracy_mean"] for (a, s, seed), p in done.items()}
    args.ratios = {k: load(p)[-1]["uncompressed_bytes"] / load(p)[-1]["bytes"] for k, p in done.items()
                   if load(p)[-1]["bytes"]}
    for alg, base in (("cocol", "none"), ("dinno", "none")):
        ref = table.get((alg, base, "final"))
        if not ref:
            continue
        ref93 = table.get((alg, base, 0.93)) or []
        for spec in args.compressors:
            final = table.get((alg, spec, "final"))
            mb93 = table.get((alg, spec, 0.93)) or []
            if not final or spec == base:
                continue
            pairs = [(finals[(alg, base, sd)], finals[(alg, spec, sd)]) for sd in args.seeds
                     if (alg, base, sd) in finals and (alg, spec, sd) in finals]
            loss = 100 * sum(b - c for b, c in pairs) / len(pairs)
            ratio = [load(p)[-1]["uncompressed_bytes"] / load(p)[-1]["bytes"] for (a, s, _), p in done.items()
                     if a == alg and s == spec]
            frac = (sum(mb93) / len(mb93)) / (sum(ref93) / len(ref93)) if mb93 and ref93 else None
            lines.append(f"- {alg} {spec} ({sum(ratio) / len(ratio):.1f}× fewer bytes a message, {len(pairs)} "
                         f"paired seeds): final accuracy {loss:+.2f} points below {base} (negative: above); "
                         + (f"bytes to 93 %: {frac:.3f} of {base}'s (1/{1 / frac:.1f})" if frac else
                            "does not reach 93 % within the budget in any seed" if not mb93 else
                            f"{base} does not reach 93 %"))
    lines += ["", "## Reading", ""] + verdicts(table, finals, args) + [
        "", "Why top-k and rand-k lag: CoCoL's local steps are Adam steps, which move every coordinate by about "
        "lr each step, so the public copies of θ̂ and y trail by many rounds when a message carries a few "
        "percent of the coordinates; sign and QSGD carry every coordinate coarsely and keep up. DiNNO's dual "
        "ascent amplifies the copies' lag (its least-squares test diverges with top-10 % at γ = 1), which is "
        "why its aggressive settings fall behind. `paper` runs without error feedback, as the reference did: "
        "the quantization noise of the trackers is never corrected and accumulates."]
    plot = plot_curves(args, done)
    if plot:
        lines += ["", f"![accuracy against MB]({os.path.relpath(plot, os.path.dirname(args.page))})"]
    lines += ["", "Commands of the individual runs (from the checkout; `python` then these):", "", "```"]
    rel = argparse.Namespace(**{**vars(args), "data_dir": args.data_dir and os.path.relpath(args.data_dir, ROOT)})
    for (alg, spec, seed), path in sorted(done.items()):
        lines.append(shlex.join(command(alg, spec, seed, rel, os.path.relpath(path, ROOT))[1:]))
    lines += ["```", ""]
    with open(args.page, "w") as f:
        f.write("\n".join(lines))
    print(f"wrote {args.page}")


def verdicts(table, finals, args):
    """The issue's targets, computed from the table (nothing here is typed in by hand)."""
    out = []

    def loss(alg, spec):
        pairs = [(finals[(alg, "none", sd)], finals[(alg, spec, sd)]) for sd in args.seeds
                 if (alg, "none", sd) in finals and (alg, spec, sd) in finals]
        return 100 * sum(b - c for b, c in pairs) / len(pairs) if pairs else None

    ref = table.get(("cocol", "none", 0.93)) or []
    full = [s for s in args.compressors if s != "none" and len(table.get(("cocol", s, 0.93)) or []) == len(args.seeds)]
    if ref and full:
        best = min(full, key=lambda s: sum(table[("cocol", s, 0.93)]) / len(table[("cocol", s, 0.93)]))
        frac = (sum(table[("cocol", best, 0.93)]) / len(table[("cocol", best, 0.93)])) / (sum(ref) / len(ref))
        drop = loss("cocol", best)
        out.append(f"- CoCoL: the fewest bytes to 93 % (every seed) take `{best}`: 1/{1 / frac:.1f} of uncompressed "
                   f"CoCoL's ({'meets' if frac <= 1 / 16 else 'misses'} the 1/16 target), losing {drop:.2f} points "
                   f"of final accuracy ({'within' if drop <= 0.5 else 'above'} the 0.5 target).")
    good = [s for s in args.compressors if s != "none" and (loss("dinno", s) or 1.0) <= 0.5]
    ratios = {}
    for spec in good:
        ratio_rows = [r for (a, sp, sd), r in args.ratios.items() if a == "dinno" and sp == spec]
        if ratio_rows:
            ratios[spec] = sum(ratio_rows) / len(ratio_rows)
    if ratios:
        spec = max(ratios, key=ratios.get)
        out.append(f"- DiNNO: the most compressed setting within 0.5 points of uncompressed DiNNO's final accuracy "
                   f"is `{spec}`, {ratios[spec]:.1f}× fewer bytes a message "
                   f"({'meets' if ratios[spec] >= 7 else 'misses'} the 7× target).")
    return out or ["- not enough finished runs for the targets yet."]


def plot_curves(args, done):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return None
    algs = [a for a in args.algorithms if any(k[0] == a for k in done)]
    if not algs:
        return None
    fig, axes = plt.subplots(1, len(algs), figsize=(5 * len(algs), 4), squeeze=False)
    for ax, alg in zip(axes[0], algs):
        for spec in args.compressors:
            runs = [[r for r in load(p) if r["bytes"] > 0] for (a, s, _), p in sorted(done.items())
                    if a == alg and s == spec]  # round 0 sent nothing: no place on a log axis
            if not runs:
                continue
            n = min(len(r) for r in runs)
            mb = [sum(r[i]["bytes"] for r in runs) / len(runs) / 1e6 for i in range(n)]
            acc = [[r[i]["accuracy_mean"] for r in runs] for i in range(n)]
            line, = ax.plot(mb, [sum(a) / len(a) for a in acc], label=spec)
            ax.fill_between(mb, [min(a) for a in acc], [max(a) for a in acc], alpha=0.2, color=line.get_color())
        ax.set_xscale("log")
        ax.set_title(f"{alg}: band = range over seeds")
        ax.set_xlabel("MB on the wire (10 robots)")
        ax.set_ylabel("mean validation accuracy")
        ax.set_ylim(0, 1)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    path = os.path.join(os.path.dirname(args.page), "compression", "accuracy_vs_mb.png")
    os.makedirs(os.path.dirname(path), exist_ok=True)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algorithms", nargs="+", default=ALGORITHMS, choices=ALGORITHMS)
    ap.add_argument("--compressors", nargs="+", default=COMPRESSORS)
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, default=600)
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time (each uses one core)")
    ap.add_argument("--data-dir", default=os.path.join(ROOT, "..", "shared", "data", "mnist"))
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "compression"))
    ap.add_argument("--page", default=os.path.join(ROOT, "docs", "results", "compression.md"))
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--produced-by", default=None,
                    help="the page's first line when the runs came from several invocations (markdown)")
    args = ap.parse_args(argv)
    args.argv = sys.argv[1:] if argv is None else argv
    env = dict(os.environ, OMP_NUM_THREADS="1")
    plan = [(alg, spec, seed) for seed in args.seeds for alg in args.algorithms for spec in args.compressors]

    def settings(key):
        alg, spec, seed = key
        return {"rounds": args.rounds, "eval_every": args.eval_every, "compression": spec, "seed": seed}

    if not args.report_only:
        def one(key):
            out = run_dir(args.runs, *key)
            try:
                run_job(command(*key, args, out), out, settings(key), ROOT, env)
            except Exception as exc:  # a diverged run is a result too: keep going, report it
                print(f"!! {key}: {exc} (see {out}.txt)", flush=True)
        with ThreadPoolExecutor(args.jobs) as pool:
            list(pool.map(one, plan))
    done = {key: run_dir(args.runs, *key) for key in plan if finished(run_dir(args.runs, *key), settings(key))}
    args.failed = {key: run_dir(args.runs, *key) for key in plan
                   if key not in done and os.path.exists(run_dir(args.runs, *key) + ".txt")}
    report(args, done)


if __name__ == "__main__":
    main()
