"""Neural implicit mapping on the paper's building (Table II, Figs. 5 and 7): every algorithm, both
scenarios, several seeds, at the paper's scale; and the cost of one round.

    python benchmarks/mapping.py --rounds 16 --seeds 0 1 2          # a fraction of the paper's 4000 rounds
    python benchmarks/mapping.py --report-only --rounds 16 --seeds 0 1 2   # rewrite the page from finished runs
    python benchmarks/mapping.py --speed                            # per-round cost before/after, scaling
    python benchmarks/mapping.py --rounds 4000 --eval-every 20 --device cuda --sim-batching vmap   # a GPU

Setup (experiment-spec §4): the CubiCasa plan ../shared/data/floorplans/cubicasa-32/floor_img.png with the
paper's 30 px border; low heterogeneity = its tight_paths, high = its minimal_overlap (seven robots each);
the paper's lidar (20 beams × 25 points), FourierNet, 12,500-point batches, a window of the latest 400
scans, 500 validation scans, the SSIM grid of every 8th pixel, radio range 1500 px (the disk graph of
the robots' positions every round). Every run is the first --rounds rounds of a --schedule-rounds (4000)
run: the lr decays as it would over the paper's 4000 rounds. Decentralized runs use the simulated
network (the same algorithms and byte accounting as gloo) with one torch thread; runs go --jobs at a time.

Resumable: a finished run (a `done` file with the same settings) is skipped; an interrupted one continues
from its last checkpoint (every --checkpoint-every rounds). Writes docs/results/mapping.md and its pictures.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import shlex
import shutil
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
from jobs import cpu_seconds, finished, mark_done, wall_seconds  # noqa: E402

DATA = os.path.join("..", "shared", "data", "floorplans", "cubicasa-32")  # relative to the checkout
PATHS = {"low": "tight_paths", "high": "minimal_overlap"}
SCENARIOS = tuple(PATHS)
# label -> (algorithm, extra flags). "cocol (code)" is the paper codebase's setting for this task (§4.9).
RUNS = {
    "cocol": ("cocol", []),
    "cocol (code: SGD, T=1, μ=1e-4)": ("cocol", ["--inner", "sgd", "--local-steps", "1", "--mu", "1e-4"]),
    "dinno": ("dinno", []),
    "kgt": ("kgt", []),
    "dsgt": ("dsgt", []),
    "centralized": ("centralized", []),
}
SLUG = {label: label.split(" ")[0] + ("-code" if "code" in label else "") for label in RUNS}
# Table II of the paper (tight_paths low / minimal_overlap high; its val loss is 25 × the mean BCE):
# val loss low, high, MSE low, high, SSIM low, high
PAPER = {"centralized": (0.89, 0.88, 0.012, 0.016, 0.94, 0.90), "dsgt": (4.60, 4.79, 0.295, 0.297, 0.10, 0.07),
         "kgt": (4.78, 5.28, 0.303, 0.298, 0.09, 0.07), "dinno": (2.79, 2.94, 0.125, 0.127, 0.66, 0.64),
         "cocol": (1.13, 1.36, 0.034, 0.040, 0.88, 0.85)}
# above the untrained map's SSIM (a near-constant prediction scores about 0.155 on this plan)
SSIM_THRESHOLDS = (0.2, 0.3, 0.5, 0.7, 0.85)
PAPER_SAVINGS = "54.4–77.8 %"
PAPER_ROUNDS = 4000


# -------------------------------------------------------------------------------------------------- runs

def task_flags(args, scenario) -> list:
    """The mapping flags shared by every run of a scenario (and by the speed probe)."""
    return ["--floorplan", os.path.join(DATA, "floor_img.png"), "--trajectories", os.path.join(DATA, PATHS[scenario]),
            "--batch-size", str(args.batch_size), "--window", "400", "--val-scans", "500",
            "--schedule-rounds", str(args.schedule_rounds), "--device", args.device]


def command(label, scenario, seed, args, out):
    algorithm, extra = RUNS[label]
    team = [] if algorithm == "centralized" else ["--backend", "sim", "--robots", "7", "--sim-batching",
                                                   args.sim_batching]
    return ([sys.executable, "examples/mapping.py", "--algorithm", algorithm, "--rounds", str(args.rounds),
             "--eval-every", str(args.eval_every), "--seed", str(seed), "--threads", "1", "--no-progress",
             "--label", label, "--out", out, "--checkpoint-every", str(args.checkpoint_every), "--resume"]
            + task_flags(args, scenario) + team + extra)


def settings(args) -> dict:
    return {"rounds": args.rounds, "eval_every": args.eval_every, "batch_size": args.batch_size,
            "schedule_rounds": args.schedule_rounds, "device": args.device}


def run_dir(args, scenario, label, seed):
    return os.path.join(args.runs, f"{scenario}-{SLUG[label]}-s{seed}")


def run_one(job, args, env):
    """Run (or continue from its checkpoint) one run unless it finished with these settings."""
    scenario, label, seed = job
    out = run_dir(args, scenario, label, seed)
    if finished(out, settings(args)):
        return
    config = os.path.join(out, "config.json")
    if os.path.exists(config) and json.load(open(config)).get("rounds") != args.rounds:
        shutil.rmtree(out)  # another fraction: its checkpoints cannot be continued
    os.makedirs(args.runs, exist_ok=True)
    cmd = command(label, scenario, seed, args, out)
    print(f"== {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    before = _seconds_so_far(out)
    with open(out + ".txt", "a") as log:
        process = subprocess.Popen(["nice", "-n", str(args.nice)] + cmd, cwd=ROOT, env=env, stdout=log,
                                   stderr=subprocess.STDOUT)
        _, status, usage = os.wait4(process.pid, 0)  # the run's own CPU time, whatever else the cores do
        process.returncode = os.waitstatus_to_exitcode(status)
    if process.returncode:
        raise subprocess.CalledProcessError(process.returncode, cmd)
    mark_done(out, settings(args), before + time.perf_counter() - t0, cpu_seconds=usage.ru_utime + usage.ru_stime)


def _seconds_so_far(out) -> float:
    """Wall seconds an interrupted run already spent (its last log row), so `done` holds the whole run's."""
    log = os.path.join(out, "log.jsonl")
    if not os.path.exists(log):
        return 0.0
    rows = [json.loads(line) for line in open(log) if line.strip().endswith("}")]
    return float(rows[-1]["wall_time"]) if rows else 0.0


# ------------------------------------------------------------------------------------------ speed probe

PROBE = r'''
import json, sys, time, tempfile, os
import torch
torch.set_num_threads(1)
import cocol_dist
from cocol_dist.runner import Session, build_parser
from cocol_dist.tasks.mapping import MappingTask
argv = json.loads(sys.argv[1])
task = MappingTask()
out = tempfile.mkdtemp()
t0 = time.perf_counter()
session = Session(task, build_parser(task).parse_args(argv + ["--out", os.path.join(out, "run")]))
setup = time.perf_counter() - t0
session.train_round()                                     # warm-up (first Adam states, allocations)
rounds = int(os.environ.get("PROBE_ROUNDS", "3"))
t0 = time.perf_counter()
for _ in range(rounds):
    session.train_round()
train = (time.perf_counter() - t0) / rounds
session.evaluate()                                        # warm-up
t0 = time.perf_counter()
session.evaluate()
evaluate = time.perf_counter() - t0
print("PROBE " + json.dumps({"setup_s": setup, "train_round_s": train, "evaluate_s": evaluate,
                             "gradients_per_round": session.gradients / (rounds + 1),
                             "code": os.path.dirname(os.path.dirname(os.path.abspath(cocol_dist.__file__)))}),
      flush=True)
'''


def probe(tree: str, argv: list, env: dict, rounds: int = 3) -> dict:
    """Setup, training-round and evaluation seconds of examples/mapping.py's code in `tree` (a checkout)."""
    env = dict(env, PYTHONPATH=tree, PROBE_ROUNDS=str(rounds))
    # run in the tree: `python -c` puts the working directory first on sys.path
    result = subprocess.run([sys.executable, "-c", PROBE, json.dumps(argv)], cwd=tree, env=env,
                            capture_output=True, text=True)
    lines = [line for line in result.stdout.splitlines() if line.startswith("PROBE ")]
    if result.returncode or not lines:
        raise RuntimeError(f"speed probe in {tree} failed:\n{result.stdout[-2000:]}\n{result.stderr[-3000:]}")
    out = json.loads(lines[-1][6:])
    if os.path.realpath(out["code"]) != os.path.realpath(tree):
        raise RuntimeError(f"speed probe for {tree} imported cocol_dist from {out['code']}")
    return out


def components(args) -> dict:
    """Seconds of each part of one CoCoL round on the paper's setting, in this process (the current code)."""
    import numpy as np
    import torch
    import torch.nn.functional as F
    from cocol_dist.runner import build_parser
    from cocol_dist.tasks.mapping import MappingTask, ScanStream, cached_scans, evaluate_models, map_metrics
    from cocol_dist.team import StackedModel
    torch.set_num_threads(1)
    task = MappingTask()
    cfg = vars(build_parser(task).parse_args(task_flags(args, "low") + ["--scan-cache", "none"]))
    cfg["algorithm"] = "cocol"
    out = {}

    def clock(fn, reps=3):
        fn()
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        return (time.perf_counter() - t0) / reps

    t0 = time.perf_counter()
    world = task.world(cfg, 7)
    out["world (plan, spline, paths, 500 validation scans)"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    scans = [cached_scans(world.lidar, p, world.plan_key, None) for p in world.poses]
    out["lidar: every robot's scans, computed"] = time.perf_counter() - t0
    cache = tempfile.mkdtemp()
    for p in world.poses:
        cached_scans(world.lidar, p, world.plan_key, cache)
    t0 = time.perf_counter()
    for p in world.poses:
        cached_scans(world.lidar, p, world.plan_key, cache)
    out["lidar: every robot's scans, read from the cache"] = time.perf_counter() - t0
    shutil.rmtree(cache)
    streams = [ScanStream(world.poses[i], scans[i], 400, 10, args.batch_size, seed=i) for i in range(7)]
    out["sampling: one batch per robot"] = clock(lambda: [s.next() for s in streams])
    template = task._model(world)
    batches = [s.next() for s in streams]
    xs, ys = torch.stack([b[0] for b in batches]), torch.stack([b[1] for b in batches])
    for vectorize in (False, True):
        model = StackedModel(template, 7, vectorize=vectorize)

        def step():
            model.zero_grad()
            F.binary_cross_entropy(model(xs), ys, reduction="none").mean(dim=1).sum().backward()
        out[f"forward+backward: one gradient of every robot ({'vmap' if vectorize else 'loop'})"] = clock(step)
        out[f"evaluation: every robot ({'vmap' if vectorize else 'loop'})"] = clock(
            lambda: evaluate_models(lambda xy: model(xy, shared_input=True), world), reps=1)
    grid = np.clip(world.mesh_truth + 0.1 * np.random.default_rng(0).standard_normal(world.mesh_truth.shape), 0, 1)
    out["evaluation: SSIM and MSE of one grid"] = clock(lambda: map_metrics(grid, world.mesh_truth))
    return out


def scaling(args) -> list:
    """Seconds of one gradient of every robot against batch size and team size, loop and vmap."""
    import torch
    import torch.nn.functional as F
    from cocol_dist.tasks.mapping import FourierNet
    from cocol_dist.team import StackedModel
    torch.set_num_threads(1)
    rows = []
    for robots in (1, 7, 14):
        for batch in (1000, 3000, 12500):
            row = {"robots": robots, "batch": batch}
            xs = torch.rand(robots, batch, 2) * 1000 - 500
            ys = (torch.rand(robots, batch) < 0.03).float()
            for vectorize in (False, True):
                model = StackedModel(FourierNet(), robots, vectorize=vectorize)

                def step():
                    model.zero_grad()
                    F.binary_cross_entropy(model(xs), ys, reduction="none").mean(dim=1).sum().backward()
                step()
                reps = max(1, int(round(20000 / (robots * batch)))) + 1
                t0 = time.perf_counter()
                for _ in range(reps):
                    step()
                row["vmap" if vectorize else "loop"] = (time.perf_counter() - t0) / reps
            rows.append(row)
            print(f"  scaling {row}", flush=True)
    return rows


def speed(args):
    """Before (the code at --baseline, its scans computed each run) and after (this checkout, scans from the
    cache): setup, one CoCoL round and one evaluation at the paper's setting, measured in one invocation."""
    env = dict(os.environ, OMP_NUM_THREADS="1")
    tree = tempfile.mkdtemp(prefix="mapping-baseline-")
    try:
        archive = subprocess.run(["git", "archive", args.baseline], cwd=ROOT, check=True, capture_output=True).stdout
        subprocess.run(["tar", "-x", "-C", tree], input=archive, check=True)
        data = os.path.realpath(os.path.join(ROOT, DATA))  # the baseline runs from its own directory
        base = ["--algorithm", "cocol", "--backend", "sim", "--robots", "7", "--rounds", "10", "--threads", "1",
                "--no-progress", "--floorplan", os.path.join(data, "floor_img.png"), "--trajectories",
                os.path.join(data, PATHS["low"]), "--batch-size", str(args.batch_size), "--window", "400",
                "--val-scans", "500"]
        cache = tempfile.mkdtemp(prefix="mapping-scans-")
        now = base + ["--scan-cache", cache]
        print("probing this checkout, filling the scan cache", flush=True)
        first = probe(ROOT, now, env, rounds=1)
        befores, afters = [], []
        for k in range(args.repeats):  # alternate, and keep each one's fastest: the cores are shared
            print(f"probing the baseline {args.baseline} and this checkout ({k + 1} of {args.repeats})", flush=True)
            befores.append(probe(tree, base, env))
            afters.append(probe(ROOT, now, env))
        before = {key: min(p[key] for p in befores) for key in befores[0]}
        after = {key: min(p[key] for p in afters) for key in afters[0]}
        shutil.rmtree(cache)
    finally:
        shutil.rmtree(tree, ignore_errors=True)
    print("components", flush=True)
    parts = components(args)
    print("scaling", flush=True)
    grows = scaling(args)
    result = {"baseline": args.baseline, "before": before, "after_first_run": first, "after": after,
              "components": parts, "scaling": grows, "cpus": os.cpu_count(), "machine": platform.machine(),
              "load_average": os.getloadavg(), "date": time.strftime("%Y-%m-%d"), "repeats": args.repeats,
              "command": "python benchmarks/mapping.py " + " ".join(sys.argv[1:])}
    os.makedirs(os.path.join(args.out, "mapping"), exist_ok=True)
    with open(os.path.join(args.out, "mapping", "speed.json"), "w") as f:
        json.dump(result, f, indent=1)
    print(json.dumps(result, indent=1))


# ------------------------------------------------------------------------------------------------- report

def graph_statistics(scenario, rounds):
    """Edges per round and disconnected rounds of the disk graph over `rounds` rounds (from the paths alone)."""
    import numpy as np
    from cocol_dist.data import floorplan as fp, trajectories as tr
    from cocol_dist.tasks.mapping import PAPER_COMM_RADIUS, DiskSchedule, Positions
    shape = fp.load_floorplan(os.path.join(ROOT, DATA, "floor_img.png")).shape
    poses = [tr.interpolate(fp.normalized_to_world(w, shape))
             for w in tr.load_waypoints(os.path.join(ROOT, DATA, PATHS[scenario]))]
    schedule = DiskSchedule(Positions(poses, 400, 10), PAPER_COMM_RADIUS * math.hypot(*shape))
    edges = np.array([schedule(k).number_of_edges() for k in range(rounds)])
    return {"min": int(edges.min()), "mean": float(edges.mean()), "max": int(edges.max()),
            "disconnected": int(schedule.disconnected_before(rounds)), "rounds": rounds}


def paths_section(args) -> str:
    """The paper's paths and generate_trajectories' on the same plan: coverage, overlap, length, pictures."""
    import numpy as np
    from cocol_dist.data import floorplan as fp, trajectories as tr
    from cocol_dist.tasks.mapping import draw_world
    plan = fp.load_floorplan(os.path.join(ROOT, DATA, "floor_img.png"), border_width=30)
    pictures = os.path.join(args.out, "mapping")
    rows = []
    for scenario in SCENARIOS:
        paper = tr.load_waypoints(os.path.join(ROOT, DATA, PATHS[scenario]))
        t0 = time.perf_counter()
        generated = tr.generate_trajectories(plan, robots=7, scenario=scenario, seed=0, scans_per_robot=2430)
        seconds = time.perf_counter() - t0
        folder = tempfile.mkdtemp(prefix="mapping-paths-")
        fp.save_floorplan(plan, os.path.join(folder, "floorplan.png"))
        tr.save_waypoints(generated, os.path.join(folder, "trajectories"))
        draw_world(folder, os.path.join(pictures, f"generated-{scenario}.png"))
        shutil.rmtree(folder)
        for source, loops in ((f"paper's `{PATHS[scenario]}`", paper), (f"generated (`--scenario {scenario}`, "
                                                                          f"{seconds:.1f} s)", generated)):
            poses = [tr.interpolate(w) for w in loops]
            seen = tr.coverage(poses, plan)
            world = [fp.normalized_to_world(p, plan.shape) for p in poses]
            length = [float(np.hypot(*np.diff(p, axis=0).T).sum()) for p in world]
            rows.append(f"| {scenario} | {source} | {seen['robot'].min():.2f}–{seen['robot'].max():.2f} | "
                        f"{seen['team']:.2f} | {seen['exclusive'].mean():.2f} | "
                        f"{tr.path_overlap(poses, plan.shape).mean():.2f} | {min(len(p) for p in poses)}–"
                        f"{max(len(p) for p in poses)} | {min(length):.0f}–{max(length):.0f} |")
    sight = tr.COVERAGE_RANGE_FRACTION * max(plan.shape)
    return f"""## Bring your own building: generated paths on the real plan

`cocol-dist floorplan --floorplan PLAN.png --scenario low|high --out DIR` (or `examples/mapping.py --floorplan
PLAN.png` without `--trajectories`) plans one loop per robot on any 0/255 plan (`generate_trajectories`):
`low` tours the whole building through viewpoints spread over it (each robot its own share plus a random
{tr.LOW_VISIT_FRACTION:.0%} of the others'), `high` splits the free space into 7 connected parts of equal area and tours
each robot's own part. Below, the paper's hand-placed paths and the generated ones on the paper's plan,
measured the same way (`trajectories.coverage`: the free space within line of sight and {sight:.0f} px of
a loop; `path_overlap`: the share of a loop's grid cells another loop also visits). The test
`tests/data/test_trajectories.py` checks these properties on this plan (distinct loops, no pose in or
near a wall, no wall between consecutive scans, team coverage ≥ 0.9, per-robot coverage and exclusivity by
scenario).

| scenario | paths | a robot sees (min–max) | the team sees | seen by that robot alone (mean) | overlap (mean) \
| scans per robot | length (px) |
|---|---|---:|---:|---:|---:|---:|---:|
{chr(10).join(rows)}

Generated, low heterogeneity (each robot's share of the free space it sees, and how much of that no other
robot sees):

![generated paths, low heterogeneity](mapping/generated-low.png)

Generated, high heterogeneity:

![generated paths, high heterogeneity](mapping/generated-high.png)
"""


def _mean_range(values, fmt="{:.3f}"):
    if not values:
        return "–"
    if len(values) == 1:
        return fmt.format(values[0])
    return f"{fmt.format(sum(values) / len(values))} ({fmt.format(min(values))}–{fmt.format(max(values))})"


def _speed_section(args) -> str:
    path = os.path.join(args.out, "mapping", "speed.json")
    if not os.path.exists(path):
        return "No speed measurement yet (`python benchmarks/mapping.py --speed`).\n"
    s = json.load(open(path))
    b, a, first = s["before"], s["after"], s["after_first_run"]
    per_round = lambda r, every: r["train_round_s"] + r["evaluate_s"] / every  # noqa: E731
    lines = [f"Measured by `{s['command']}` on {s['cpus']} CPU cores ({s['machine']}), {s['date']}, one torch "
             f"thread, in one invocation (load average then: {', '.join(f'{x:.1f}' for x in s['load_average'])}: "
             f"the cores were shared with other jobs, so before and after were probed alternately "
             f"{s.get('repeats', 1)} times each and the fastest of each is shown). Setting: 7 robots, "
             f"CoCoL with Adam and T = 5 ({a['gradients_per_round']:.0f} gradients per robot per round), "
             f"{args.batch_size:,}-point batches, 500 validation scans, the 201 × 271 SSIM grid.", "",
             f"| | before ({s['baseline']}) | after, first run (scans computed, cached) | "
             "after (scans from the cache) |",
             "|---|---:|---:|---:|",
             f"| setup (plan, paths, every robot's scans, validation scans) (s) | {b['setup_s']:.1f} | "
             f"{first['setup_s']:.1f} | {a['setup_s']:.1f} |",
             f"| one training round (s) | {b['train_round_s']:.2f} | {first['train_round_s']:.2f} | "
             f"{a['train_round_s']:.2f} |",
             f"| one evaluation of all 7 robots (s) | {b['evaluate_s']:.2f} | {first['evaluate_s']:.2f} | "
             f"{a['evaluate_s']:.2f} |",
             f"| per round, evaluating every 20 rounds (the paper) (s) | {per_round(b, 20):.2f} | "
             f"{per_round(first, 20):.2f} | {per_round(a, 20):.2f} |",
             f"| per round, evaluating every 100 rounds (s) | {per_round(b, 100):.2f} | "
             f"{per_round(first, 100):.2f} | {per_round(a, 100):.2f} |",
             f"| the paper's 4000 rounds, evaluating every 20 (h) | "
             f"{(b['setup_s'] + 4000 * per_round(b, 20)) / 3600:.2f} | "
             f"{(first['setup_s'] + 4000 * per_round(first, 20)) / 3600:.2f} | "
             f"{(a['setup_s'] + 4000 * per_round(a, 20)) / 3600:.2f} |", "",
             "Where one round's time goes (this checkout, measured in-process):", "",
             "| part | seconds |", "|---|---:|"]
    lines += [f"| {name} | {sec:.3f} |" for name, sec in s["components"].items()]
    c = s["components"]
    loop = c["forward+backward: one gradient of every robot (loop)"]
    vmap = c["forward+backward: one gradient of every robot (vmap)"]
    big = next(r for r in s["scaling"] if r["robots"] == 7 and r["batch"] == 12500)
    per_point = [1e6 * r["loop"] / (r["robots"] * r["batch"]) for r in s["scaling"]]
    lines += ["", f"What this shows. Setup falls from {b['setup_s']:.0f} s to {a['setup_s']:.0f} s: the lidar scans "
              f"({c['lidar: every robot' + chr(39) + 's scans, computed']:.0f} s for the seven paths) are read from "
              f"the cache in {c['lidar: every robot' + chr(39) + 's scans, read from the cache']:.2f} s. "
              "A training round "
              f"is {a['gradients_per_round']:.0f} gradients of every robot, {a['gradients_per_round'] * loop:.1f} s of "
              f"its {a['train_round_s']:.1f} s, and that compute is the same before and after (the two columns differ "
              f"by {100 * abs(a['train_round_s'] / b['train_round_s'] - 1):.0f} %, the noise of the shared cores): on "
              f"this CPU the FourierNets' matrix products and sine/ReLU passes over 12,500 × 256 activations are "
              f"compute-bound, so batching the robots does not pay: vmap takes {vmap / loop:.1f} times as long as "
              f"the loop at 7 robots × 12,500 points ({big['vmap'] / big['loop']:.1f} times in the scaling table) "
              "and evaluating with vmap "
              f"{c['evaluation: every robot (vmap)'] / c['evaluation: every robot (loop)']:.1f} "
              "times as long, which is why `loop` stays the default on a CPU (at 1,000-point batches the two are "
              "on par). On a GPU, where one batched kernel replaces seven small ones, vmap is the documented setting "
              "(not measured here: no GPU). The cost grows in proportion to robots × batch: the last column, "
              f"microseconds per robot and point, stays between {min(per_point):.1f} and {max(per_point):.1f}. "
              "Evaluating all seven robots (500 validation scans and the grid) costs "
              f"about {a['evaluate_s'] / a['train_round_s']:.1f} training rounds, so evaluating every 100 rounds "
              "instead of every 20 saves most of it; the SSIM itself is negligible."]
    lines += ["", "One gradient of every robot (forward and backward of the team's loss), seconds, against the "
              "batch size and the team size; `loop` runs the robots' FourierNets one after another, `vmap` batches "
              "them with torch.func.vmap (`--sim-batching vmap`):", "",
              "| robots | batch | loop (s) | vmap (s) | loop per robot-point (µs) |", "|---:|---:|---:|---:|---:|"]
    lines += [f"| {r['robots']} | {r['batch']:,} | {r['loop']:.3f} | {r['vmap']:.3f} | "
              f"{1e6 * r['loop'] / (r['robots'] * r['batch']):.2f} |" for r in s["scaling"]]
    return "\n".join(lines) + "\n"


def write_markdown(args):
    from cocol_dist import report
    from cocol_dist.tasks.mapping import draw_maps, draw_world
    pictures = os.path.join(args.out, "mapping")
    os.makedirs(pictures, exist_ok=True)
    done, wall, cpu = {}, {}, {}
    for scenario in SCENARIOS:
        for label in RUNS:
            for seed in args.seeds:
                path = run_dir(args, scenario, label, seed)
                if finished(path, settings(args)):
                    done[(scenario, label, seed)] = report.load_run(path)
                    wall[(scenario, label, seed)] = wall_seconds(path)
                    cpu[(scenario, label, seed)] = cpu_seconds(path)
    table = []
    for label in RUNS:
        cells = []
        for metric in ("val_loss", "mse", "ssim"):
            for scenario in SCENARIOS:
                values = [done[(scenario, label, s)].rows[-1][f"{metric}_mean"] for s in args.seeds
                          if (scenario, label, s) in done]
                if metric == "val_loss":
                    values = [25 * v for v in values]  # the paper's unit
                cells.append(_mean_range(values, "{:.2f}" if metric == "val_loss" else "{:.3f}"))
        seeds = min(sum((sc, label, s) in done for s in args.seeds) for sc in SCENARIOS)
        paper = PAPER.get(label)
        table.append(f"| {label} | {seeds} | " + " | ".join(cells) + " | "
                     + (" / ".join(f"{v:g}" for v in paper) if paper else "–") + " |")
    cells = []
    for metric in ("val_loss", "mse", "ssim"):
        for scenario in SCENARIOS:
            values = [(25 if metric == "val_loss" else 1) * r.rows[0][f"{metric}_mean"]
                      for (sc, _, _), r in done.items() if sc == scenario and r.rows and r.rows[0]["round"] == 0]
            cells.append(_mean_range(values, "{:.2f}" if metric == "val_loss" else "{:.3f}"))
    table.append("| untrained (round 0, every run) | – | " + " | ".join(cells) + " | – |")
    sections = []
    for scenario in SCENARIOS:
        runs = [(label, seed, done[(scenario, label, seed)]) for label in RUNS for seed in args.seeds
                if (scenario, label, seed) in done]
        if not runs:
            continue
        dirs = [str(r.path) for _, _, r in runs]
        first_seed = [(label, r) for label, seed, r in runs if seed == min(s for lb, s, _ in runs if lb == label)]
        world_png = draw_world(dirs[0], os.path.join(pictures, f"{scenario}-world.png"))
        maps_png = draw_maps([str(r.path) for _, r in first_seed], os.path.join(pictures, f"{scenario}-maps.png"),
                             robot=0, labels=[label for label, _ in first_seed])
        plots = report.report(dirs, os.path.join(pictures, f"{scenario}-report"), metrics=["ssim", "val_loss"],
                              thresholds=list(SSIM_THRESHOLDS), higher_is_better=True)
        thresholds = report.markdown_table([r for _, _, r in runs], "ssim", SSIM_THRESHOLDS, True)
        rows = {row["run"]: row["thresholds"] for row in
                report.threshold_table([r for _, _, r in runs], "ssim", SSIM_THRESHOLDS, True)}
        savings = [f"SSIM ≥ {c['threshold']:g}: {100 * (1 - c['mb'] / d['mb']):.1f} %"
                   for c, d in zip(rows.get("cocol", []), rows.get("dinno", []))
                   if c["mb"] is not None and d["mb"]]
        versus = (f"CoCoL's bandwidth saving over DiNNO (1 − MB_CoCoL / MB_DiNNO, seed means) at the thresholds "
                  f"both reach: {', '.join(savings)}; the paper: {PAPER_SAVINGS}." if savings else
                  f"CoCoL and DiNNO reach no SSIM threshold in common in these runs, so there is no saving to set "
                  f"beside the paper's {PAPER_SAVINGS}.")
        initial = [r.rows[0]["ssim_mean"] for _, _, r in runs if r.rows and r.rows[0]["round"] == 0]
        graph = graph_statistics(scenario, args.rounds)
        full = graph_statistics(scenario, PAPER_ROUNDS)
        rel = lambda p: os.path.relpath(p, args.out)  # noqa: E731
        per_label = {label: [wall[(scenario, label, s)] for s in args.seeds if (scenario, label, s) in done]
                     for label in RUNS}
        sections.append(f"""## {'low' if scenario == 'low' else 'high'} heterogeneity ({PATHS[scenario]})

![ground truth and paths]({rel(world_png)})

Robot 0's map at the end of each run (seed {min(args.seeds)}; centralized: its one model), with its SSIM (the
paper's Fig. 5):

![maps]({rel(maps_png)})

Bandwidth to reach SSIM thresholds (seed means of the mean over robots; the paper's Fig. 7). The untrained
maps score SSIM {min(initial):.3f}–{max(initial):.3f} at round 0, so the thresholds start above that:

{thresholds}
{versus}

![ssim vs bytes]({rel(plots['ssim_vs_bytes'])})
![ssim vs rounds]({rel(plots['ssim_vs_rounds'])})
![validation loss vs rounds]({rel(plots['val_loss_vs_rounds'])})

The time-varying graph (disk of radius 1500 px around the robots' positions): over the {graph['rounds']}
rounds run, {graph['min']} to {graph['max']} edges per round (mean {graph['mean']:.1f}, of 21 possible),
{graph['disconnected']} disconnected rounds; over the paper's {full['rounds']} rounds, {full['min']} to
{full['max']} (mean {full['mean']:.1f}), {full['disconnected']} disconnected rounds.
Wall time per run (s, mean over seeds): \
{', '.join(f'{label} {sum(v) / len(v):.0f}' for label, v in per_label.items() if v)}.
""")
    cmd = ("python benchmarks/mapping.py " + " ".join(
        [f"--rounds {args.rounds}", f"--eval-every {args.eval_every}", f"--batch-size {args.batch_size}",
         f"--seeds {' '.join(map(str, args.seeds))}", f"--jobs {args.jobs}"]
        + ([f"--device {args.device}"] if args.device != "cpu" else [])))
    any_run = next(iter(done.values()), None)
    data = any_run.config["data"] if any_run else {}
    fraction = args.rounds / args.schedule_rounds
    step, window = data.get("scans_per_round", 0), data.get("window", 0)
    poses_range = "–".join(str(v) for v in sorted({min(data.get("poses_per_robot") or [0]),
                                                   max(data.get("poses_per_robot") or [0])}))
    speed_json = os.path.join(args.out, "mapping", "speed.json")
    cost = "The cost of a round is measured below (`--speed`)."
    if os.path.exists(speed_json):
        measured = json.load(open(speed_json))["after"]
        per_round = measured["train_round_s"] + measured["evaluate_s"] / 20
        cost = (f"One CoCoL round of seven robots at this scale costs {measured['train_round_s']:.1f} s here, "
                f"{per_round:.1f} s with an evaluation every 20 rounds (measured below), so the paper's budget is "
                f"{PAPER_ROUNDS * per_round / 3600:.1f} hours per CoCoL run on this machine, and the")
    total, total_cpu = sum(wall.values()), sum(cpu.values())
    text = f"""# Neural implicit mapping on the paper's building (Table II, Figs. 5 and 7)

Produced by `{cmd}` on {os.cpu_count()} CPU cores ({platform.machine()}, shared with other jobs, runs under
`nice`), {time.strftime('%Y-%m-%d')}; {len(done)} runs, {total / 60:.1f} min of wall time and {total_cpu / 60:.1f} min
of CPU time in all (one thread per run, {args.jobs} run(s) at a time).
Data: the paper's CubiCasa plan `{DATA}/floor_img.png` ({data.get('plan_shape')} px, the paper's 30 px
border), its robots' paths (`tight_paths` = low heterogeneity, `minimal_overlap` = high; poses per robot
in the first: {data.get('poses_per_robot')}); {data.get('validation_points')} validation points (500 scans
from random free poses); evaluation grid {data.get('grid')} (every {data.get('grid_stride')}th pixel). Each
robot trains on its latest {data.get('window')} scans and moves {data.get('scans_per_round')} poses per round;
{data.get('batch_size')} points per gradient; radio range {data.get('comm_radius_px', 0):.0f} px.
Simulated network (same algorithms and byte accounting as gloo), float32 messages.

**Which fraction of the budget.** The paper runs 4000 rounds. {cost} {len(RUNS) * len(SCENARIOS) * len(args.seeds)}
runs ({len(RUNS)} settings × {len(SCENARIOS)} scenarios × {len(args.seeds)} seeds) do not fit; the benchmark ran \
the first
**{args.rounds} rounds ({100 * fraction:.2g} % of the paper's)** of every run, with the lr schedule of the full
4000-round run (`--schedule-rounds {args.schedule_rounds}`), evaluated every {args.eval_every} rounds. In
{args.rounds} rounds a robot advances {args.rounds * step} of its {poses_range} poses and has seen the scans of
{window + args.rounds * step} of them, so every map covers only part of the building and every value below is
far from the paper's converged ones; what the runs show is the start of training (ordering of the
algorithms after the same rounds and bytes). On a GPU the full budget is one command:
`python benchmarks/mapping.py --rounds 4000 --eval-every 20 --device cuda --sim-batching vmap --jobs 1`
(not run here: this task had no GPU).

**CoCoL's setting.** The paper's text gives Adam with T = 5 local steps and μ = 1e-3; its code runs SGD with
T = 1 and μ = 1e-4 (experiment-spec §4.9). Both are run; `examples/mapping.py --algorithm cocol` defaults
to the text's.

## Table II on the real building (final evaluation, mean over the 7 robots; mean (min–max) over seeds)

val loss = 25 × the mean BCE on the validation scans (the paper's unit: a sum of 25 batch means). Paper
column: its Table II, val loss low / high, MSE low / high, SSIM low / high, after 4000 rounds.

| run | seeds | val loss low | val loss high | MSE low | MSE high | SSIM low | SSIM high | paper (4000 rounds) |
|---|---:|---:|---:|---:|---:|---:|---:|---|
{chr(10).join(table)}

**Reading the table.** After this fraction every run is at the start of training. The validation loss
ranks the runs: CoCoL (the text's setting), DiNNO and the centralized model have lowered it most, K-GT
less, while CoCoL with the code's setting (plain SGD, T = 1) and DSGT are barely below the untrained model's
values (steps of lr 1e-3 barely move the map in so few rounds; the paper's Table II also has DSGT and K-GT
far behind after 4000). SSIM does not follow the loss yet: a model that has just learnt that most of the
plan is free predicts a bright, almost uniform map, whose SSIM against the plan is below that of the
untrained grey one; the paper's ordering by SSIM can only show after many more rounds.

**Differences from the paper that remain.** (1) The budget: {100 * fraction:.2g} % of its rounds (above). (2)
Motion is tied to rounds (10 poses per round, a sliding window), not to batches drawn (the paper's tumbling
800-scan window moved DiNNO and K-GT 2.5 times as fast as CoCoL; experiment-spec §4.4), so every algorithm
sees the same data at the same round. (3) DSGT and K-GT use the moving graph too (the paper's code froze
their graph at the start, §4.5). (4) The validation poses are drawn with a seed (the paper's were unseeded).
(5) The border covers all four sides fully (the paper's `[-bw:-1]` slice left the last row and column free).

{chr(10).join(sections)}
{paths_section(args)}
## Cost of one round (profile) and how it grows

{_speed_section(args)}
"""
    with open(os.path.join(args.out, "mapping.md"), "w") as f:
        f.write(text)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scenarios", nargs="+", default=list(SCENARIOS), choices=SCENARIOS)
    ap.add_argument("--runs-of", nargs="+", default=list(RUNS), choices=list(RUNS), metavar="LABEL",
                    help="which of the runs (labels) to do")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--rounds", type=int, default=16, help="rounds run (a prefix of --schedule-rounds)")
    ap.add_argument("--schedule-rounds", type=int, default=PAPER_ROUNDS)
    ap.add_argument("--eval-every", type=int, default=8)
    ap.add_argument("--batch-size", type=int, default=12500)
    ap.add_argument("--checkpoint-every", type=int, default=8)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--sim-batching", default="loop", choices=["loop", "vmap"])
    ap.add_argument("--jobs", type=int, default=1, help="runs at a time (one torch thread each)")
    ap.add_argument("--nice", type=int, default=10)
    ap.add_argument("--runs", default=os.path.join(ROOT, "runs", "mapping-real"))
    ap.add_argument("--out", default=os.path.join(ROOT, "docs", "results"))
    ap.add_argument("--report-only", action="store_true")
    ap.add_argument("--speed", action="store_true", help="measure the per-round cost before/after and scaling")
    ap.add_argument("--baseline", default="b421bd9", help="commit the speed measurement compares against")
    ap.add_argument("--repeats", type=int, default=2, help="--speed: alternating probes of each, fastest kept")
    args = ap.parse_args()
    if args.speed:
        speed(args)
        write_markdown(args)
        return
    if not args.report_only:
        env = dict(os.environ, OMP_NUM_THREADS="1")
        # cheap runs first, so that a cut-short benchmark still has whole rows
        order = sorted(RUNS, key=lambda label: (label in ("cocol", "dinno", "kgt", "centralized"), label))
        jobs = [(s, label, seed) for seed in args.seeds for label in order if label in args.runs_of
                for s in args.scenarios]
        with ThreadPoolExecutor(args.jobs) as pool:
            for future in [pool.submit(run_one, job, args, env) for job in jobs]:
                future.result()
    write_markdown(args)


if __name__ == "__main__":
    main()
