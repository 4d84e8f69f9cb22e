"""Predator-prey with decentralized PPO (paper Fig. 6): every algorithm × several seeds.

    python benchmarks/marl.py                           # cocol dinno kgt dsgt centralized × seeds 0 1 2
    python benchmarks/marl.py --report-only             # rewrite docs/results/marl.md from finished runs
    # the paper's full budget (10M timesteps = 3572 iterations, 5 seeds), 16 runs at a time on a 16-core machine:
    python benchmarks/marl.py --iterations 3572 --seeds 0 1 2 3 4 --jobs 16

Every run steps --envs batched tensor worlds per process (default 14: one rollout's 14 episodes at
once; `cocol_dist.envs.batched_predator_prey`, a port of the mpe2 dynamics). Decentralized runs use
--backend sim by default (the three predators in one process, the same algorithm code and byte
accounting as three gloo ranks; a test checks both give the same run) or --backend gloo (three
torchrun processes over K3); centralized is one process. --jobs runs that many at a time (default 1:
two shared cores). Writes docs/results/marl.md with the reward curves (band = min..max over seeds),
final rewards and the timesteps and bytes to the paper's reward thresholds; re-running skips finished
runs, so an interrupted benchmark resumes where it stopped.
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
from jobs import finished, run_job, wall_seconds  # noqa: E402

ALGORITHMS = ["cocol", "dinno", "kgt", "dsgt", "centralized"]
PAPER_ITERATIONS = 3572  # 10M of the paper's timesteps at 2800 per iteration
ADAM_BASED = {"cocol", "dinno", "centralized"}  # their lr is --adam-lr; DSGT/K-GT keep their SGD steps
# experiment-spec §6: mean of the last 100 iterations' avg_ep_rews after 10M timesteps (2021 DiNNO runs)
PAPER_FINAL = {"centralized": 444.8, "dinno": 423.6, "dsgt": 24.6}
# experiment-spec §6: first timestep at which the 50-iteration smoothed mean exceeds 0 / 200 / 400
THRESHOLDS = (0.0, 200.0, 400.0)
PAPER_CROSSINGS = {"centralized": ("0.75M", "2.03M", "6.31M"), "dinno": ("2.66M", "5.61M", "9.10M")}
TAIL = 100  # iterations averaged for the "final reward" column (the paper's last 100)
SMOOTH = 50  # iterations in the moving average whose first crossing of a threshold is reported (the paper's)


def command(alg, seed, args, out):
    base = ["examples/marl.py", "--algorithm", alg, "--seed", str(seed), "--iterations", str(args.iterations),
            "--envs", str(args.envs), "--threads", "1", "--no-progress", "--label", alg, "--out", out]
    if alg in ADAM_BASED and args.adam_lr:
        base += ["--lr", str(args.adam_lr)]
    if alg == "centralized":
        return [sys.executable] + base
    if args.backend == "sim":
        return [sys.executable] + base + ["--backend", "sim"]
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "3"] + base


def settings(args) -> dict:
    return {"iterations": args.iterations, "adam_lr": args.adam_lr, "envs": args.envs, "backend": args.backend}


def run_dir(args, alg, seed):
    return os.path.join(args.runs, f"{alg}-seed{seed}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--algorithms", nargs="+", default=ALGORITHMS)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--iterations", type=int, default=PAPER_ITERATIONS,
                    help=f"PPO iterations per run (the paper: {PAPER_ITERATIONS} = 10M of its timesteps)")
    ap.add_argument("--adam-lr", type=float, default=0.0,
                    help="lr of the Adam-based runs (0: the paper's 3e-4)")
    ap.add_argument("--envs", type=int, default=14,
                    help="batched worlds per process (14: a rollout's episodes at once)")
    ap.add_argument("--backend", default="sim", choices=["sim", "gloo"],
                    help="decentralized runs: the three predators in one process (sim) or three gloo processes")
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time")
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "marl-envs"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--report-only", action="store_true")
    args = ap.parse_args()
    if not args.report_only:
        env = dict(os.environ, OMP_NUM_THREADS="1")
        # seeds outermost: a partial benchmark still covers every algorithm
        todo = [(alg, seed) for seed in args.seeds for alg in args.algorithms
                if not finished(run_dir(args, alg, seed), settings(args))]
        if args.jobs <= 1:
            for alg, seed in todo:
                out = run_dir(args, alg, seed)
                run_job(command(alg, seed, args, out), out, settings(args), ROOT, env)
                write_markdown(args)
        else:
            from concurrent.futures import ThreadPoolExecutor
            with ThreadPoolExecutor(args.jobs) as pool:
                jobs = [pool.submit(run_job, command(alg, seed, args, run_dir(args, alg, seed)),
                                    run_dir(args, alg, seed), settings(args), ROOT, env) for alg, seed in todo]
                for job in jobs:
                    job.result()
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
                if rewards.size < SMOOTH:
                    continue
                smooth = np.convolve(rewards, np.ones(SMOOTH) / SMOOTH, mode="valid")  # smooth[i]: rows i..i+S-1
                above = np.nonzero(smooth >= t)[0]
                if above.size:
                    row = run.rows[above[0] + SMOOTH - 1]
                    hits.append((row["env_steps"], row["bytes"] / 1e6))
            cells.append((hits, len(seeds)))
        out[alg] = cells
    return out


# The optimizer's compression settings (added to cocol_dist while this benchmark's first runs were made) at their
# uncompressed defaults change nothing: re-running a seed-0 run of cocol and of dsgt with them gave the same
# rewards and bytes bit for bit over 60 iterations. A run directory written before they existed lacks the keys;
# dropping them at these defaults lets such runs group with newer ones as seeds of one experiment.
UNCOMPRESSED = {"error_feedback": False, "consensus_step": 1.0}  # and "compression" with every stream "=none"


def load(path):
    run = report.load_run(path)
    opt = run.config.get("optimizer") or {}
    if all(tok.endswith("=none") for tok in str(opt.get("compression", "")).split()):
        opt.pop("compression", None)
        for key, default in UNCOMPRESSED.items():
            if opt.get(key, default) == default:
                opt.pop(key, None)
    return run


def write_markdown(args):
    pictures = os.path.join(args.out, "marl")
    os.makedirs(pictures, exist_ok=True)
    runs, wall = [], {}
    for alg in args.algorithms:
        for seed in args.seeds:
            path = run_dir(args, alg, seed)
            if finished(path, settings(args)):
                runs.append(load(path))
                wall.setdefault(alg, []).append(wall_seconds(path))
    if not runs:
        return
    plot_steps = report.plot_metric(runs, "reward", "env_steps", os.path.join(pictures, "reward_vs_env_steps.png"),
                                    band="auto")
    plot_bytes = report.plot_metric(runs, "reward", "bytes", os.path.join(pictures, "reward_vs_bytes.png"),
                                    band="auto")
    finals, seeds_done = {}, {}
    for run in runs:
        rewards = [row["reward_mean"] for row in run.rows]
        finals.setdefault(run.config["algorithm"], []).append(float(np.mean(rewards[-TAIL:])))
        seeds_done.setdefault(run.config["algorithm"], []).append(run.config["seed"])
    start = float(np.mean([run.rows[0]["reward_mean"] for run in runs]))
    crossings = smoothed_crossings(runs, THRESHOLDS)
    header = "| algorithm | " + " | ".join(
        f"timesteps to ≥ {t:g} (paper's) | MB to ≥ {t:g} | seeds" for t in THRESHOLDS) + " |"
    table_lines = [header, "|---|" + "---:|---:|---:|" * len(THRESHOLDS)]
    for alg, cells in crossings.items():
        parts = []
        paper = PAPER_CROSSINGS.get(alg, ("–",) * len(THRESHOLDS))
        for (hits, n), ref in zip(cells, paper):
            if hits:
                parts += [f"{4 * np.mean([h[0] for h in hits]) / 1e6:.2f}M ({ref})",
                          f"{np.mean([h[1] for h in hits]):,.0f}", f"{len(hits)}/{n}"]
            else:
                parts += [f"never ({ref})", "–", f"0/{n}"]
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
    order = " > ".join(sorted(finals, key=lambda a: -np.mean(finals[a])))
    from cocol_dist.tasks.marl import watch
    first = next(r for r in runs if r.config["algorithm"] == runs[0].config["algorithm"])
    gif = watch(str(first.path), os.path.join(pictures, f"{first.config['algorithm']}-episode.gif"),
                seed=first.config["seed"], envs=first.config.get("envs") or 0)
    iterations = args.iterations
    steps = runs[0].rows[-1]["env_steps"]
    cmd = "python benchmarks/marl.py " + " ".join(
        [f"--algorithms {' '.join(args.algorithms)}", f"--seeds {' '.join(map(str, args.seeds))}",
         f"--iterations {iterations}", f"--envs {args.envs}", f"--backend {args.backend}"]
        + ([f"--adam-lr {args.adam_lr:g}"] if args.adam_lr else []))
    lr_text = (f"the Adam-based runs (CoCoL, DiNNO, centralized) use lr {args.adam_lr:g} (`--adam-lr`), not the "
               "paper's 3e-4" if args.adam_lr else "the paper's: Adam lr 3e-4 (CoCoL, DiNNO, centralized)")
    backend = ("`--backend sim`: the three predators in one process, the same algorithm code and byte accounting as "
               "three gloo processes over K3 (tests/tasks/test_marl_task.py checks the two give the same run)"
               if args.backend == "sim" else "three gloo processes (torchrun, one per predator) over K3")
    rel = lambda p: os.path.relpath(p, args.out)  # noqa: E731
    counts = ", ".join(f"{a} {len(seeds_done[a])}" for a in args.algorithms if a in seeds_done)
    text = f"""# Predator-prey with decentralized PPO (paper Fig. 6)

Produced by `nice -n 10 {cmd}` on {psutil.cpu_count()} CPU cores ({platform.machine()}, shared with
other jobs), {time.strftime('%Y-%m-%d')}. Finished runs so far: {counts} seed(s).
Environment: the paper's scenario (3 learned predators, a heuristic prey, 8 fixed landmarks) in
{args.envs} batched tensor worlds per run (`cocol_dist.envs.batched_predator_prey`, a port of the mpe2
`simple_tag` dynamics that the tests match to mpe2 within 1e-6; [env_speed.md](env_speed.md) for its
speed), 14 episodes of 50 env cycles per iteration, Monte-Carlo returns (γ = 0.99), clip 0.2, fixed
action covariance 0.5·I, 5 PPO epochs (centralized 10). Decentralized runs: {backend}.

**Budget.** {iterations} iterations = {steps:,} env cycles = {4 * steps / 1e6:.2f}M of the paper's timesteps per run,
**{100 * 4 * steps / 10_000_000:.0f} % of its 10M**. Step sizes are {lr_text}; DSGT α = 1e-2 (actor) and 1e-5
(critic), K-GT γ = 1e-2. The full budget is `python benchmarks/marl.py --iterations {PAPER_ITERATIONS} --seeds 0 1 2 3 4
--jobs 16` (one command; --jobs runs 16 at a time on a 16-core machine).
Some runs were made before the optimizer gained its compression settings and some after; at the
uncompressed defaults, 60 iterations of cocol and of dsgt (seed 0) re-run with the newer code gave the older
runs' rewards and bytes bit for bit, so all are plotted as seeds of one experiment.

## Final reward (mean over the last {TAIL} iterations, as the paper; mean and range over seeds)

| algorithm | final reward | seeds' range | seeds | lr | rounds per iteration | paper (10M steps) | wall s per run |
|---|---:|---:|---:|---:|---:|---:|---:|
{chr(10).join(lines)}

Ordering of the final rewards: {order} (the paper's Fig. 6: centralized > DiNNO > DSGT > DSGD; it has no
CoCoL- or K-GT-PPO). Random policy (the first iteration of every run, mean over runs): {start:.1f}.

## Reward against environment steps and against learning bytes

Line: mean over seeds of the reward (summed over the three predators, averaged over the iteration's 14
episodes); band: min..max over seeds. The paper's timesteps are 4 × env steps.

![reward vs env steps]({rel(plot_steps)})

![reward vs bytes]({rel(plot_bytes)})

One episode of {first.config['algorithm']}'s final policies (seed {first.config['seed']}, mean actions, world 0 of
{first.config.get('envs') or 1} batched worlds drawn by mpe2's renderer; red: predators, green: the prey;
`python examples/marl.py --watch RUN_DIR --envs {first.config.get('envs') or 0} --video episode.gif`):

![episode]({rel(gif)})

## Timesteps and bytes to the paper's reward thresholds

A seed reaches a threshold when its reward averaged over {SMOOTH} consecutive iterations first does (the
paper's smoothing); the cells are the mean over the seeds that reach it, in the paper's timesteps, with
the paper's figure in brackets (experiment-spec §6; "–": not in the paper). Bytes are learning traffic
only, summed over the three robots (centralized: 0).

{table}"""
    with open(os.path.join(args.out, "marl.md"), "w") as f:
        f.write(text)


if __name__ == "__main__":
    main()
