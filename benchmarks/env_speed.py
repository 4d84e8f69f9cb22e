"""Predator-prey environment steps per second: today's mpe2 loop vs the batched tensor worlds, one core.

    python benchmarks/env_speed.py                     # writes docs/results/env_speed.md
    python benchmarks/env_speed.py --envs 1 14 512 --seconds 2

One process, one torch thread, everything measured in the same run (so on the same load). An env
step is one env cycle of one world (3 predator actions + the heuristic prey); episode resets (50
cycles each) are included. Actions are fixed random arrays, so the numbers are the simulator's alone;
the rollout rows add the policy: one PPO iteration's 14 episodes with three actors sampling actions
(`ppo.collect` on mpe2, `ppo.collect_batched` on 14 batched worlds, i.e. `--envs 14`).
Each figure is the median of --repeats timings of --seconds each.
"""
from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time

import numpy as np
import psutil
import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from cocol_dist.envs.batched_predator_prey import BatchedPredatorPrey  # noqa: E402
from cocol_dist.envs.predator_prey import PredatorPrey  # noqa: E402
from cocol_dist.rl import ppo  # noqa: E402


def timed(fn, seconds: float) -> float:
    """Steps per second of `fn() -> steps`, called until `seconds` have passed."""
    steps, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        steps += fn()
    return steps / (time.perf_counter() - start)


def mpe2_rate(seconds: float) -> float:
    env = PredatorPrey(seed=0)
    env.reset()
    actions = np.random.default_rng(0).uniform(-0.2, 1.2, (256, 3, 5))
    k = [0]

    def chunk():
        for _ in range(50):
            _, _, info = env.step(actions[k[0] % 256])
            k[0] += 1
            if info["done"]:
                env.reset()
        return 50
    return timed(chunk, seconds)


def batched_rate(n: int, seconds: float) -> float:
    env = BatchedPredatorPrey(n, seed=0)
    env.reset()
    actions = torch.from_numpy(np.random.default_rng(0).uniform(-0.2, 1.2, (8, n, 3, 5)))
    k = [0]

    def chunk():
        for _ in range(10):
            _, _, info = env.step(actions[k[0] % 8])
            k[0] += 1
            if info["done"]:
                env.reset()
        return 10 * n
    return timed(chunk, seconds)


def rollout_rate(batched: bool, seconds: float) -> float:
    torch.manual_seed(0)
    actors = [ppo.Actor() for _ in range(3)]
    policy = ppo.team_policy(actors, torch.Generator().manual_seed(0))
    env = BatchedPredatorPrey(ppo.EPISODES_PER_ITERATION, seed=0) if batched else PredatorPrey(seed=0)
    collect = ppo.collect_batched if batched else ppo.collect
    return timed(lambda: collect(env, policy, ppo.EPISODES_PER_ITERATION).env_steps, seconds)


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--envs", type=int, nargs="+", default=[1, 14, 128, 512, 2048])
    ap.add_argument("--seconds", type=float, default=3.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results", "env_speed.md"))
    args = ap.parse_args()
    torch.set_num_threads(1)

    def median(fn):
        return statistics.median(fn() for _ in range(args.repeats))

    base = median(lambda: mpe2_rate(args.seconds))
    print(f"mpe2: {base:,.0f} steps/s", flush=True)
    rows = []
    for n in args.envs:
        rate = median(lambda: batched_rate(n, args.seconds))
        rows.append((n, rate))
        print(f"batched N={n}: {rate:,.0f} steps/s ({rate / base:.1f}x)", flush=True)
    roll_mpe2 = median(lambda: rollout_rate(False, args.seconds))
    roll_batched = median(lambda: rollout_rate(True, args.seconds))
    print(f"rollout: mpe2 {roll_mpe2:,.0f}, batched 14 worlds {roll_batched:,.0f} steps/s", flush=True)

    cmd = "python benchmarks/env_speed.py " + " ".join(
        [f"--envs {' '.join(map(str, args.envs))}", f"--seconds {args.seconds:g}", f"--repeats {args.repeats}"])
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    table = "\n".join(f"| batched, N = {n} | {rate:,.0f} | {rate / base:.1f}× |" for n, rate in rows)
    text = f"""# Predator-prey environment speed: mpe2 vs batched tensor worlds

Produced by `nice -n 10 {cmd}` on {cpu_name()} ({psutil.cpu_count()} cores, shared with other jobs:
1-minute load average {load:.1f} at the end), torch {torch.__version__}, one process, one torch thread,
{time.strftime('%Y-%m-%d')}. Every number comes from this one run (median of {args.repeats} timings of
{args.seconds:g} s each), so the baseline and the batched worlds ran under the same load.

An env step is one env cycle of one world: three predator actions plus the heuristic prey, the paper's
scenario (`cocol_dist.envs.predator_prey` on mpe2, `cocol_dist.envs.batched_predator_prey` for N worlds
at once, float64 like mpe2). Episode resets (every 50 cycles) are included; actions are fixed random
arrays.

| simulator | env steps / s | vs mpe2 |
|---|---:|---:|
| mpe2 `simple_tag` (today's loop, one world) | {base:,.0f} | 1× |
{table}

With the policy: one PPO iteration's rollout (14 episodes of 50 cycles, three actors sampling actions):

| rollout | env steps / s | vs mpe2 |
|---|---:|---:|
| `ppo.collect`, one mpe2 world | {roll_mpe2:,.0f} | 1× |
| `ppo.collect_batched`, 14 batched worlds (`--envs 14`) | {roll_batched:,.0f} | {roll_batched / roll_mpe2:.1f}× |

At the paper's batch (14 episodes per iteration) the batched worlds step 14 at a time; the large-N rows
are what a rollout of hundreds of episodes per iteration would get (`--envs N --episodes N`), which is
not the paper's PPO batch.
"""
    with open(args.out, "w") as f:
        f.write(text)
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
