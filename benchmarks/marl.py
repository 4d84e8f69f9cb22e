"""Predator-prey with decentralized PPO (paper Fig. 6): every algorithm × several seeds.

    python benchmarks/marl.py                           # cocol dinno kgt dsgt centralized × seeds 0 1
    python benchmarks/marl.py --report-only             # rewrite docs/results/marl.md from finished runs

Each decentralized run is three gloo processes (torchrun, one per predator) over the complete graph
K3; centralized is one process. Runs go one at a time (three lock-stepped processes already fill two
cores). Writes docs/results/marl.md with the reward-vs-steps plot (band = min..max over seeds) and the
bytes to reward thresholds; re-running skips finished runs.
"""
from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import numpy as np
import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist import report  # noqa: E402
from jobs import finished as _finished, run_job, wall_seconds  # noqa: E402

ALGORITHMS = ["cocol", "dinno", "kgt", "dsgt", "centralized"]
ADAM_BASED = {"cocol", "dinno", "centralized"}  # their lr is --adam-lr; DSGT/K-GT keep their SGD steps
# experiment-spec §6: mean of the last 100 iterations' avg_ep_rews after 10M timesteps (2021 DiNNO runs)
PAPER_FINAL = {"centralized": 444.8, "dinno": 423.6, "dsgt": 24.6}
TAIL = 20  # iterations averaged for the "final reward" column
SMOOTH = 20  # iterations in the moving average whose first crossing of a threshold is reported


def command(alg, seed, args, out):
    base = ["examples/marl.py", "--algorithm", alg, "--seed", str(seed), "--iterations", str(args.iterations),
            "--no-progress", "--label", alg, "--out", out]
    if alg in ADAM_BASED and args.adam_lr:
        base += ["--lr", str(args.adam_lr)]
    if alg == "centralized":
        return [sys.executable] + base
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "3"] + base


def settings(args) -> dict:
    return {"iterations": args.iterations, "adam_lr": args.adam_lr}


def run_dir(args, alg, seed):
    return os.path.join(args.runs, f"{alg}-seed{seed}")


def finished(path, args) -> bool:
    return _finished(path, settings(args))


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algorithms", nargs="+", default=ALGORITHMS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    ap.add_argument("--iterations", type=int, default=300)
    ap.add_argument("--adam-lr", type=float, default=1e-3,
                    help="lr of the Adam-based runs (paper: 3e-4 over 3572 iterations; 0 keeps the default)")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "marl"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if not args.report_only:
        env = dict(os.environ, OMP_NUM_THREADS="1")
        for seed in args.seeds:  # seeds outermost: a partial benchmark still covers every algorithm
            for alg in args.algorithms:
                out = run_dir(args, alg, seed)
                if not finished(out, args):
                    run_job(command(alg, seed, args, out), out, settings(args), ROOT, env)
                    write_markdown(args)
    write_markdown(args)


def smoothed_crossings(runs, thresholds):
    """Per algorithm: for each threshold, the env steps and learning MB at which each seed's reward,
    averaged over the last SMOOTH iterations, first reaches it (the paper's smoothed curve), as the
    mean over the seeds that reach it, with how many do."""
    out = {}
    for alg in dict.fromkeys(r.config["algorithm"] for r in runs):
        seeds = [r for r in runs if r.config["algorithm"] == alg]
        cells = []
        for t in thresholds:
            hits = []
            for run in seeds:
                rewards = np.array([row["reward_mean"] for row in run.rows])
                smooth = np.convolve(rewards, np.ones(SMOOTH) / SMOOTH, mode="valid")  # smooth[i]: rows i..i+S-1
                above = np.nonzero(smooth >= t)[0]
                if above.size:
                    row = run.rows[above[0] + SMOOTH - 1]
                    hits.append((row["env_steps"], row["bytes"] / 1e6))
            cells.append((hits, len(seeds)))
        out[alg] = cells
    return out


def write_markdown(args):
    pictures = os.path.join(args.out, "marl")
    os.makedirs(pictures, exist_ok=True)
    runs, wall = [], {}
    for alg in args.algorithms:
        for seed in args.seeds:
            path = run_dir(args, alg, seed)
            if finished(path, args):
                runs.append(report.load_run(path))
                wall.setdefault(alg, []).append(wall_seconds(path))
    if not runs:
        return
    plot_steps = report.plot_metric(runs, "reward", "env_steps", os.path.join(pictures, "reward_vs_env_steps.png"),
                                    band="auto")
    plot_bytes = report.plot_metric(runs, "reward", "bytes", os.path.join(pictures, "reward_vs_bytes.png"),
                                    band="auto")
    finals = {}
    for run in runs:
        rewards = [row["reward_mean"] for row in run.rows]
        finals.setdefault(run.config["algorithm"], []).append(float(np.mean(rewards[-TAIL:])))
    start = float(np.mean([run.rows[0]["reward_mean"] for run in runs]))
    best = max(np.mean(v) for v in finals.values())
    thresholds = [round(start + q * (best - start), 1) for q in (0.25, 0.5, 0.75)]
    crossings = smoothed_crossings(runs, thresholds)
    header = "| algorithm | " + " | ".join(f"env steps to ≥ {t:g} | MB to ≥ {t:g} | seeds" for t in thresholds) + " |"
    table_lines = [header, "|---|" + "---:|---:|---:|" * len(thresholds)]
    for alg, cells in crossings.items():
        parts = []
        for hits, n in cells:
            if hits:
                parts += [f"{np.mean([h[0] for h in hits]):,.0f}", f"{np.mean([h[1] for h in hits]):.1f}",
                          f"{len(hits)}/{n}"]
            else:
                parts += ["never", "–", f"0/{n}"]
        table_lines.append(f"| {alg} | " + " | ".join(parts) + " |")
    table = "\n".join(table_lines) + "\n"
    lines = []
    for alg in args.algorithms:
        if alg not in finals:
            continue
        cfg = next(r.config for r in runs if r.config["algorithm"] == alg)
        values = finals[alg]
        lines.append(f"| {alg} | {np.mean(values):.1f} | {min(values):.1f} … {max(values):.1f} | {len(values)} | "
                     f"{cfg['optimizer']['lr']:g} | {cfg['data']['rounds_per_iteration']} | "
                     f"{PAPER_FINAL.get(alg, '–')} | {np.mean(wall[alg]):.0f} |")
    from cocol_dist.tasks.marl import watch
    first = next(r for r in runs if r.config["algorithm"] == runs[0].config["algorithm"])
    gif = watch(str(first.path), os.path.join(pictures, f"{first.config['algorithm']}-episode.gif"))
    iterations = args.iterations
    steps = runs[0].rows[-1]["env_steps"]
    cmd = "python benchmarks/marl.py " + " ".join(
        [f"--algorithms {' '.join(args.algorithms)}", f"--seeds {' '.join(map(str, args.seeds))}",
         f"--iterations {iterations}", f"--adam-lr {args.adam_lr:g}"])
    rel = lambda p: os.path.relpath(p, args.out)  # noqa: E731
    text = f"""# Predator-prey with decentralized PPO (paper Fig. 6)

Produced by `{cmd}` on {psutil.cpu_count()} CPU cores ({platform.machine()}), {time.strftime('%Y-%m-%d')}.
Environment: mpe2 `simple_tag` with the paper's scenario (3 learned predators, a heuristic prey, 8 fixed
landmarks; `cocol_dist.envs.predator_prey`), 14 episodes of 50 env cycles per iteration, Monte-Carlo
returns (γ = 0.99), clip 0.2, fixed action covariance 0.5·I. Decentralized runs: three gloo processes over
the complete graph K3; every process steps its own identical copy of the world and the robots exchange
their actions every step (environment traffic, not counted in `bytes`).

**Budget.** {iterations} iterations = {steps:,} env cycles = {4 * steps:,} of the paper's timesteps per run,
{100 * 4 * steps / 10_000_000:.0f} % of its 10M. The paper's Adam lr 3e-4 was set for its 10M; to learn within
this budget the Adam-based runs (CoCoL, DiNNO, centralized) use lr {args.adam_lr:g} here (`--adam-lr`);
DSGT keeps the paper's α = 1e-2 (actor) and 1e-5 (critic), K-GT γ = 1e-2. The paper's final
rewards (after 10M timesteps) are therefore far above ours; the ordering is what compares.

## Final reward (mean over the last {TAIL} iterations; mean and range over seeds)

| algorithm | final reward | seeds' range | seeds | lr | rounds per iteration | paper (10M steps) | wall s per run |
|---|---:|---:|---:|---:|---:|---:|---:|
{chr(10).join(lines)}

Random policy (the first iteration of every run, mean over runs): {start:.1f}.

## Reward against environment steps and against learning bytes

Line: mean over seeds of the reward (summed over the three predators, averaged over the iteration's 14
episodes); band: min..max over seeds.

![reward vs env steps]({rel(plot_steps)})

![reward vs bytes]({rel(plot_bytes)})

One episode of {first.config['algorithm']}'s final policies (seed {first.config['seed']}, mean actions; red: predators,
green: the prey; `python examples/marl.py --watch RUN_DIR --video episode.gif`):

![episode]({rel(gif)})

## Bytes to reach reward thresholds

Thresholds at 25/50/75 % of the way from the random policy's reward to the best final reward. A seed
reaches a threshold when its reward averaged over {SMOOTH} consecutive iterations first does (the paper
also smooths); the cells are the mean over the seeds that reach it. Bytes are learning traffic only,
summed over the three robots (centralized: 0).

{table}"""
    with open(os.path.join(args.out, "marl.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
