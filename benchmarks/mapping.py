"""Neural implicit mapping (paper Table II, Figs. 4-5): all algorithms on both scenarios.

    python benchmarks/mapping.py                    # both scenarios, every algorithm, 2 runs at a time
    python benchmarks/mapping.py --report-only      # rewrite docs/results/mapping.md from finished runs

Setup: a generated floor plan (seed 0, 400×540 px), seven robots on generated closed paths of about
2,430 poses each (low heterogeneity: shared routes; high: one stretch of the building per robot),
the disk graph of their positions each round (radius 0.556 of the map diagonal, as the paper's 1500 px
of 2698), a window of the latest 400 scans, 10 poses of motion per round. Runs use the simulated
network (the same algorithms and byte accounting as gloo) with one torch thread each, --jobs at a time.
Writes docs/results/mapping.md and its pictures; re-running skips finished runs.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time
from concurrent.futures import ThreadPoolExecutor

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist import report  # noqa: E402
from jobs import finished as _finished, run_job, wall_seconds  # noqa: E402

SCENARIOS = ("low", "high")
# label -> (algorithm, extra flags). "cocol (code)" is the paper codebase's setting for this task.
RUNS = {
    "cocol": ("cocol", []),
    "cocol (code: SGD, T=1, μ=1e-4)": ("cocol", ["--inner", "sgd", "--local-steps", "1", "--mu", "1e-4"]),
    "dinno": ("dinno", []),
    "kgt": ("kgt", []),
    "dsgt": ("dsgt", []),
    "centralized": ("centralized", []),
}
SLUG = {label: label.split(" ")[0] + ("-code" if "code" in label else "") for label in RUNS}
# Table II of the paper (tight_paths plan; its val loss is 25 × the mean BCE)
PAPER = {"centralized": (0.89, 0.88, 0.012, 0.016, 0.94, 0.90), "dsgt": (4.60, 4.79, 0.295, 0.297, 0.10, 0.07),
         "kgt": (4.78, 5.28, 0.303, 0.298, 0.09, 0.07), "dinno": (2.79, 2.94, 0.125, 0.127, 0.66, 0.64),
         "cocol": (1.13, 1.36, 0.034, 0.040, 0.88, 0.85)}
SSIM_THRESHOLDS = (0.1, 0.15, 0.2, 0.3, 0.5)


def command(label, scenario, args, out):
    algorithm, extra = RUNS[label]
    return [sys.executable, "examples/mapping.py", "--algorithm", algorithm, "--scenario", scenario,
            "--rounds", str(args.rounds), "--eval-every", str(args.eval_every), "--seed", str(args.seed),
            "--batch-size", str(args.batch_size), "--threads", "1", "--no-progress", "--label", label,
            "--out", out] + ([] if algorithm == "centralized" else ["--backend", "sim", "--robots", "7"]) + extra


def settings(args) -> dict:
    return {"rounds": args.rounds, "eval_every": args.eval_every, "seed": args.seed, "batch_size": args.batch_size}


def run_dir(args, scenario, label):
    return os.path.join(args.runs, f"{scenario}-{SLUG[label]}")


def finished(path, args) -> bool:
    return _finished(path, settings(args))


def run_one(job, args, env):
    scenario, label = job
    out = run_dir(args, scenario, label)
    run_job(command(label, scenario, args, out), out, settings(args), ROOT, env)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--runs-of", nargs="+", default=list(RUNS), choices=list(RUNS), metavar="LABEL",
                    help="which of the runs (labels) to do")
    ap.add_argument("--rounds", type=int, default=800)
    ap.add_argument("--eval-every", type=int, default=50)
    ap.add_argument("--batch-size", type=int, default=2000)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=2, help="runs at a time (one torch thread each)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "mapping"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if not args.report_only:
        os.makedirs(args.runs, exist_ok=True)
        env = dict(os.environ, OMP_NUM_THREADS="1")
        jobs = [(s, label) for s in args.scenarios for label in args.runs_of]
        with ThreadPoolExecutor(args.jobs) as pool:
            for future in [pool.submit(run_one, job, args, env) for job in jobs]:
                future.result()
    write_markdown(args)


def bandwidth_bars(runs, thresholds, out_png, title):
    """The paper's Fig. 4: MB each decentralized run needed to first reach each SSIM threshold."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    rows = report.threshold_table([r for _, r in runs], "ssim", thresholds, True)
    decentralized = [(label, row) for (label, run), row in zip(runs, rows) if not run.centralized]
    fig = Figure(figsize=(6.4, 3.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    width = 0.8 / max(1, len(decentralized))
    for k, (label, row) in enumerate(decentralized):
        mb = [c["mb"] if c["round"] is not None else 0.0 for c in row["thresholds"]]
        xs = [i + k * width for i in range(len(thresholds))]
        ax.bar(xs, [m / 1e3 for m in mb], width, label=label, color=f"C{k}")
        for x, c in zip(xs, row["thresholds"]):
            if c["round"] is None:
                ax.text(x, 0, "never", rotation=90, ha="center", va="bottom", fontsize="x-small")
    ax.set_xticks([i + 0.4 - width / 2 for i in range(len(thresholds))])
    ax.set_xticklabels([f"SSIM ≥ {t:g}" for t in thresholds])
    ax.set_ylabel("GB, all robots")
    ax.set_title(title)
    ax.legend(fontsize="x-small")
    fig.tight_layout()
    fig.savefig(out_png, dpi=120)
    return out_png


def _final(run, metric):
    return run.rows[-1][f"{metric}_mean"]


def write_markdown(args):
    from cocol_dist.tasks.mapping import draw_maps, draw_world
    pictures = os.path.join(args.out, "mapping")
    os.makedirs(pictures, exist_ok=True)
    table, done, sections, wall = [], {}, [], {}
    for scenario in args.scenarios:
        for label in RUNS:
            path = run_dir(args, scenario, label)
            if finished(path, args):
                done[(scenario, label)] = report.load_run(path)
                wall[(scenario, label)] = wall_seconds(path)
    for label in RUNS:
        cells = []
        for metric in ("val_loss", "mse", "ssim"):
            for scenario in SCENARIOS:
                run = done.get((scenario, label))
                cells.append("–" if run is None else (f"{_final(run, metric):.3f}" if metric != "val_loss" else
                                                      f"{_final(run, metric):.3f} ({25 * _final(run, metric):.2f})"))
        paper = PAPER.get(label)
        paper_cells = " / ".join(f"{v:g}" for v in paper) if paper else "–"
        table.append(f"| {label} | " + " | ".join(cells) + f" | {paper_cells} |")
    for scenario in args.scenarios:
        runs = [(label, done[(scenario, label)]) for label in RUNS if (scenario, label) in done]
        if not runs:
            continue
        dirs = [str(r.path) for _, r in runs]
        world_png = draw_world(dirs[0], os.path.join(pictures, f"{scenario}-world.png"))
        maps_png = draw_maps(dirs, os.path.join(pictures, f"{scenario}-maps.png"), robot=0,
                             labels=[label for label, _ in runs])
        plots = report.report(dirs, os.path.join(pictures, f"{scenario}-report"), metrics=["ssim", "val_loss"],
                              thresholds=list(SSIM_THRESHOLDS), higher_is_better=True)
        thresholds = report.markdown_table([r for _, r in runs], "ssim", SSIM_THRESHOLDS, True)
        bars = bandwidth_bars(runs, SSIM_THRESHOLDS, os.path.join(pictures, f"{scenario}-bandwidth.png"),
                              f"bandwidth to SSIM thresholds ({scenario} heterogeneity)")
        disconnected = {label: r.rows[-1].get("disconnected_rounds") for label, r in runs
                        if r.rows[-1].get("disconnected_rounds") is not None}
        edges = [row["graph_edges"] for _, r in runs for row in r.rows if "graph_edges" in row]
        cells = {label: row["thresholds"] for (label, _), row in
                 zip(runs, report.threshold_table([r for _, r in runs], "ssim", SSIM_THRESHOLDS, True))}
        ratios = [f"{c['threshold']:g}: {c['mb'] / d['mb']:.2f}" for c, d in
                  zip(cells.get("cocol", []), cells.get("dinno", [])) if c["round"] is not None and d["round"]]
        versus = (f"CoCoL's bytes over DiNNO's at the thresholds both reach: {', '.join(ratios)} "
                  "(the paper: CoCoL saves 54.4-77.8 %, i.e. ratios 0.22-0.46)." if ratios else "")
        rel = lambda p: os.path.relpath(p, args.out)  # noqa: E731
        sections.append(f"""## {scenario} heterogeneity

![ground truth and paths]({rel(world_png)})

Robot 0's map at the end of each run (centralized: its one model), with its SSIM:

![maps]({rel(maps_png)})

Bandwidth to reach SSIM thresholds (mean over robots; the paper's Fig. 4):

{thresholds}
{versus}

![bandwidth to SSIM thresholds]({rel(bars)})
![ssim vs bytes]({rel(plots['ssim_vs_bytes'])})
![ssim vs rounds]({rel(plots['ssim_vs_rounds'])})
![validation loss vs rounds]({rel(plots['val_loss_vs_rounds'])})

Rounds with a disconnected graph (of {args.rounds}): {disconnected.get('cocol', 'n/a')}; edges of the
logged rounds' graphs: {min(edges) if edges else 'n/a'} to {max(edges) if edges else 'n/a'} (of 21 possible).
Wall time per run (s): {', '.join(f'{label} {wall[(scenario, label)]:.0f}' for label, _ in runs)}.
""")
    def versus_code(label):
        return " / ".join(f"{_final(done[(sc, label)], 'ssim'):.3f}" if (sc, label) in done else "–"
                          for sc in SCENARIOS)

    cmd = "python benchmarks/mapping.py " + " ".join(
        [f"--rounds {args.rounds}", f"--eval-every {args.eval_every}", f"--batch-size {args.batch_size}",
         f"--seed {args.seed}", f"--jobs {args.jobs}"])
    any_run = next(iter(done.values()), None)
    data = any_run.config["data"] if any_run else {}
    text = f"""# Neural implicit mapping: seven robots, one occupancy map (paper Table II, Figs. 4-5)

Produced by `{cmd}` on {psutil.cpu_count()} CPU cores ({platform.machine()}), {time.strftime('%Y-%m-%d')}.
Data: {str(data.get('source', '(no run finished yet)')).split('; paths')[0]}, {data.get('plan_shape')} px,
seven paths generated on it per scenario (poses per robot in the low scenario:
{data.get('poses_per_robot')}); {data.get('validation_points')} validation points (100 scans from random free
poses); evaluation grid {data.get('grid')} (every {data.get('grid_stride')}-th pixel). Each robot trains on its
latest {data.get('window')} scans and moves {data.get('scans_per_round')} poses per round; batch
{data.get('batch_size')} points per gradient; {args.rounds} rounds, evaluated every {args.eval_every}.
Simulated network (same algorithms and byte accounting as gloo), float32 messages.

**Choices for this machine.** The paper runs 4000 rounds with 12,500-point batches on its plan. On 2
cores we run {args.rounds} rounds with {args.batch_size}-point batches (wall times per run below), so
absolute values are lower than the paper's and runs are not converged; the comparison between
algorithms at equal rounds and bytes is the result.

**CoCoL's setting.** The paper's text gives Adam with T = 5 local steps and μ = 1e-3 for this task; its
code runs SGD with T = 1 and μ = 1e-4 (experiment-spec §4.9). Both are in the table; final SSIM, low /
high heterogeneity: text setting {versus_code('cocol')}, code setting
{versus_code('cocol (code: SGD, T=1, μ=1e-4)')}. At lr 1e-3 plain SGD moves the map too little in a budget
this size, so the text's setting is the default (`examples/mapping.py --algorithm cocol`).

## Table II analogue (final evaluation; mean over the 7 robots)

val loss = mean BCE on the validation scans, with 25 × that in parentheses (the paper's unit: a sum of 25
batch means). Paper column: its Table II values, val loss low / high, MSE low / high, SSIM low / high.

| run | val loss low | val loss high | MSE low | MSE high | SSIM low | SSIM high | paper |
|---|---:|---:|---:|---:|---:|---:|---|
{chr(10).join(table)}

{chr(10).join(sections)}
"""
    with open(os.path.join(args.out, "mapping.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
