"""Runtime of the team itself: wall time per round and peak memory for N robots as gloo processes, as
the simulated network (robots looped or vmapped), and as the paper code's plain loop over robots.

    python benchmarks/runtime.py                    # N = 10 20 50, 30 rounds of CoCoL on MNIST
    python benchmarks/runtime.py --robots 10 --rounds 10

Same work in every mode: CoCoL, T = 2 local Adam steps plus a fresh tracking gradient (T + 1 = 3
minibatch gradients of 64 images per robot per round, as the paper code does), ring graph, "two-classes"
split. Peak memory is the largest sum of resident memory over the whole process tree, sampled every
0.1 s. For gloo, the share of a round rank 0 spends inside exchanges (waiting included) is reported too.
Writes docs/results/runtime.md. Run it on an otherwise idle machine.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time

import psutil

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def sample_peak_rss(proc: subprocess.Popen, stop: threading.Event, out: list) -> None:
    peak = 0
    root = psutil.Process(proc.pid)
    while not stop.is_set():
        try:
            procs = [root] + root.children(recursive=True)
            peak = max(peak, sum(p.memory_info().rss for p in procs if p.is_running()))
        except psutil.Error:
            pass
        time.sleep(0.1)
    out.append(peak)


def run_measured(cmd, env):
    stop, peak = threading.Event(), []
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    sampler = threading.Thread(target=sample_peak_rss, args=(proc, stop, peak))
    sampler.start()
    output, _ = proc.communicate()
    stop.set()
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed:\n{output[-3000:]}")
    return output, peak[0], time.perf_counter() - t0


def runner_cmd(mode, n, rounds, out):
    common = ["examples/mnist.py", "--algorithm", "cocol", "--tracking-gradient", "fresh", "--split", "two-classes",
              "--rounds", str(rounds), "--eval-every", str(10 * rounds), "--val-subset", "100", "--no-progress",
              "--out", out]
    if mode == "gloo":
        return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n)] + common
    batching = "vmap" if mode == "sim-vmap" else "loop"
    return [sys.executable] + common + ["--backend", "sim", "--robots", str(n), "--sim-batching", batching]


def measure(mode, n, rounds, env, tmp):
    if mode != "gloo":  # one process: let torch use every core, as the N gloo processes together do
        env = dict(env, OMP_NUM_THREADS=str(psutil.cpu_count()))
    if mode == "paper-loop":
        out, peak, total = run_measured([sys.executable, "benchmarks/paper_style_loop.py", "--robots", str(n),
                                         "--rounds", str(rounds)], env)
        per_round = json.loads(out.strip().splitlines()[-1])["seconds_per_round"]
        return {"per_round": per_round, "peak": peak, "total": total, "comm": None}
    run_dir = os.path.join(tmp, f"{mode}-{n}")
    _, peak, total = run_measured(runner_cmd(mode, n, rounds, run_dir), env)
    rows = [json.loads(line) for line in open(os.path.join(run_dir, "log.jsonl"))]
    first, last = rows[0], rows[-1]
    per_round = (last["wall_time"] - first["wall_time"]) / rounds  # includes one small final evaluation
    comm = (last["communication_seconds"] - first["communication_seconds"]) / (rounds * per_round) \
        if mode == "gloo" else None
    return {"per_round": per_round, "peak": peak, "total": total, "comm": comm}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robots", type=int, nargs="+", default=[10, 20, 50])
    ap.add_argument("--rounds", type=int, default=30)
    ap.add_argument("--modes", nargs="+", default=["gloo", "sim-loop", "sim-vmap", "paper-loop"],
                    choices=["gloo", "sim-loop", "sim-vmap", "paper-loop"])
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results", "runtime.md"))
    args = ap.parse_args()
    env = dict(os.environ, OMP_NUM_THREADS="1")
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in args.robots:
            for mode in args.modes:
                print(f"== N={n} {mode}", flush=True)
                results[(n, mode)] = r = measure(mode, n, args.rounds, env, tmp)
                print(f"   {r['per_round'] * 1e3:.1f} ms/round, peak {r['peak'] / 2 ** 20:.0f} MiB, "
                      f"{r['total']:.0f} s in all", flush=True)
    lines = []
    for n in args.robots:
        ref = results[(n, "gloo")] if (n, "gloo") in results else None
        for mode in args.modes:
            r = results[(n, mode)]
            ratio = f"{r['per_round'] / ref['per_round']:.2f}" if ref else "–"
            mem = f"{r['peak'] / ref['peak']:.2f}" if ref else "–"
            comm = f"{r['comm']:.0%}" if r["comm"] is not None else "–"
            lines.append(f"| {n} | {mode} | {r['per_round'] * 1e3:.1f} | {ratio} | {r['peak'] / 2 ** 20:,.0f} | "
                         f"{mem} | {comm} | {r['total']:.0f} |")
    text = f"""# Runtime: N robots as processes, simulated, or looped

Produced by `python benchmarks/runtime.py --robots {' '.join(map(str, args.robots))} --rounds {args.rounds}`
on {psutil.cpu_count()} CPU cores ({platform.machine()}), {time.strftime('%Y-%m-%d')}. Every mode gets the whole \
machine: one torch thread per gloo process, {psutil.cpu_count()} threads for the single-process modes.

Work per round and robot: CoCoL with T = 2 local Adam steps and a fresh tracking gradient (3 minibatch
gradients of 64 MNIST images, the paper code's count), ring graph, 2 float32 vectors of 28,440 entries to
each neighbour. Modes: **gloo** — one OS process per robot (`torchrun`), real point-to-point messages;
**sim-loop** — the simulated network, all robots in one process, models evaluated one after another,
algorithm math on stacked (N, d) tensors; **sim-vmap** — the same with `torch.func.vmap` over the stacked
models; **paper-loop** — `benchmarks/paper_style_loop.py`, the paper codebase's structure (separate models,
a new Adam per robot and round, mixing per parameter tensor in Python loops).

Ratios are against gloo at the same N, measured in the same run. "comm" is the share of rank 0's round
spent inside exchanges (sending, receiving and waiting for slower neighbours); the rest is computation.
"total" is the whole command, process start-up included.

| N | mode | ms / round | time vs gloo | peak memory (MiB) | memory vs gloo | comm | total s |
|---|---|---:|---:|---:|---:|---:|---:|
{chr(10).join(lines)}
"""
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
