"""One runner for every example: common flags, seeding, the training loop, evaluation cadence, the JSONL
log, progress and final models. An example supplies a `Task` (data, model, loss, metrics, defaults).

Run directory (`--out DIR`):
    config.json        the run's full configuration, data description and graph (written once)
    log.jsonl          one row per evaluation, appended by rank 0 and flushed, never rewritten
    models/robot{i}.pt each robot's final model state_dict

Log row: round, steps and gradient_evaluations (per robot), bytes / payload_bytes / monitor_bytes
(cumulative, summed over all robots), wall_time, consensus_error, robots{metric: [per robot]} and
<metric>_mean / _min / _max. Evaluation happens before the round with that number runs (as in the
paper's code), plus once after the last round.

consensus_error = sqrt(mean_i ‖θᵢ − θ̄‖²) / ‖θ̄‖: the robots' RMS distance to their average, relative to
the average's norm (0 when every robot holds the same model).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import platform
import random
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import numpy as np
import torch

from . import runtime, topology as topo
from .algorithms import ALGORITHMS
from .optimizer import DecentralizedOptimizer
from .simnet import SimNetwork

CENTRALIZED = "centralized"
TOPOLOGIES = ("ring", "complete", "random")


@dataclass
class Robot:
    """What a task hands the runner for one robot."""
    model: torch.nn.Module
    next_loss: Callable[[], torch.Tensor]         # loss on this robot's next minibatch
    evaluate: Callable[[], Dict[str, float]]      # metrics of this robot's model on the validation set
    describe: Dict[str, object] = field(default_factory=dict)  # data facts for config.json
    save: Optional[Callable[[int], dict]] = None  # robot i's state_dict (a simulated team holds them all)


class Task:
    """Subclass per example: name, defaults, extra flags, and `robot(cfg, rank, n)`."""
    name = "task"
    metrics: tuple = ()                      # metric names evaluate() returns, the primary one first
    default_rounds = 100
    default_eval_every = 20
    default_topology = "ring"
    higher_is_better = True                  # direction of the primary metric (for --stop-at)
    sim_batching = "loop"                    # measured faster than vmap for small CNNs on CPU

    def add_arguments(self, parser: argparse.ArgumentParser) -> None:
        pass

    def algorithm_defaults(self, algorithm: str) -> dict:
        """Optimizer keyword arguments for `algorithm` (lr, lr_final, local_steps, mu, ...)."""
        return {}

    def robot(self, cfg: dict, rank: int, n: int) -> Robot:
        raise NotImplementedError

    def team(self, cfg: dict, n: int, vectorize: bool = True) -> Robot:
        """All n robots in one process for the simulated network: a `StackedModel`, a loss that sums the
        robots' own losses, and an evaluate() returning one metrics dict per robot."""
        raise NotImplementedError(f"the {self.name} task has no simulated-network version")


def build_parser(task: Task) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog=f"{task.name}.py", description=(task.__doc__ or "").strip(),
                                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    g = p.add_argument_group("run (shared by all examples)")
    g.add_argument("--algorithm", default="cocol", choices=sorted(ALGORITHMS) + [CENTRALIZED],
                   help="decentralized algorithm, or 'centralized': one process trains on the pooled data")
    g.add_argument("--topology", default=task.default_topology, choices=TOPOLOGIES,
                   help="ring; complete; random = random geometric graph with algebraic connectivity 1 ± 0.01")
    g.add_argument("--rounds", type=int, default=task.default_rounds, help="communication rounds")
    g.add_argument("--eval-every", type=int, default=task.default_eval_every,
                   help="evaluate every this many rounds")
    g.add_argument("--seed", type=int, default=0, help="seed for model init, data order and random graphs")
    g.add_argument("--backend", default="gloo", choices=["gloo", "sim"],
                   help="gloo: one process per robot (start with torchrun); sim: all --robots in this process")
    g.add_argument("--sim-batching", default=task.sim_batching, choices=["loop", "vmap"],
                   help="sim: evaluate the robots' models one after another, or batched with torch.func.vmap")
    g.add_argument("--robots", type=int, default=None,
                   help="team size for --backend sim (with gloo the team is torchrun's world size)")
    g.add_argument("--data-dir", default=None, help="directory with the task's data files")
    g.add_argument("--out", default=None, help="run directory (default: runs/<task>-<algorithm>-<time>)")
    g.add_argument("--label", default=None, help="legend name of this run in reports")
    g.add_argument("--stop-at", type=float, default=None,
                   help=f"stop after the evaluation where the mean {task.metrics[0] if task.metrics else 'metric'} "
                        "first reaches this value (bandwidth-to-target studies)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (rank 0 prints one line per evaluation)")
    h = p.add_argument_group("optimizer (defaults: the paper codebase's values for this task and algorithm)")
    h.add_argument("--lr", type=float, help="initial local step size")
    h.add_argument("--lr-final", type=float, help="final step size of a log-linear decay over the rounds")
    h.add_argument("--local-steps", type=int, help="local steps T per round (cocol, dinno, kgt, dsgd)")
    h.add_argument("--mu", type=float, help="CoCoL proximal weight μ")
    h.add_argument("--rho", type=float, help="DiNNO initial penalty ρ")
    h.add_argument("--rho-scaling", type=float, help="DiNNO per-round growth of ρ")
    h.add_argument("--outer-lr", type=float, help="K-GT outer step α")
    h.add_argument("--inner", choices=["adam", "adamw", "sgd"], help="local optimizer")
    h.add_argument("--tracking-gradient", choices=["reuse", "fresh"],
                   help="CoCoL: reuse the first local gradient as ∇L(θᵏ⁺¹) (T grads/round) or draw a fresh one (T+1)")
    task.add_arguments(p.add_argument_group(f"{task.name}"))
    return p


_OPTIMIZER_FLAGS = {"lr": "lr", "lr_final": "lr_final", "local_steps": "local_steps", "mu": "mu", "rho": "rho",
                    "rho_scaling": "rho_scaling", "outer_lr": "outer_lr", "inner": "inner",
                    "tracking_gradient": "tracking_gradient"}


def optimizer_config(task: Task, args: argparse.Namespace) -> dict:
    """Task defaults for the algorithm, overridden by the flags the user gave; rejects flags the
    algorithm does not take (one clear line instead of a silently ignored value)."""
    algorithm = args.algorithm
    cfg = dict(task.algorithm_defaults(algorithm))
    for flag, key in _OPTIMIZER_FLAGS.items():
        value = getattr(args, flag)
        if value is None:
            continue
        cls = ALGORITHMS.get(algorithm)
        takes = key in ("lr", "lr_final") or (key == "inner" and (cls is None or cls.default_inner)) or (
            cls is not None and (key in cls.hyperparameters or key in cls.options))
        if not takes:
            raise SystemExit(f"error: --{flag.replace('_', '-')} does not apply to --algorithm {algorithm}")
        cfg[key] = value
    return cfg


def log_decay(lr: float, lr_final: Optional[float], rounds: int) -> Callable[[int], float]:
    """Factor for LambdaLR: lr_k = lr · (lr_final/lr)^(k/(K−1)), the paper code's 'log' schedule."""
    if lr_final is None or rounds <= 1:
        return lambda k: 1.0
    ratio = lr_final / lr
    return lambda k: ratio ** (min(k, rounds - 1) / (rounds - 1))


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


def make_topology(kind: str, n: int, seed: int):
    if kind == "ring":
        return topo.ring(n)
    if kind == "complete":
        return topo.complete(n)
    return topo.random_geometric(n, fiedler=1.0, tol=0.01, seed=seed)


def describe_graph(graph) -> dict:
    return {"nodes": graph.number_of_nodes(), "edges": sorted([sorted(e) for e in graph.edges()]),
            "algebraic_connectivity": topo.algebraic_connectivity(graph)}


class RunLog:
    """Rank 0's writer: config once, then one appended, flushed JSONL row per evaluation."""

    def __init__(self, out_dir: str, config: dict):
        self.out_dir = out_dir
        os.makedirs(os.path.join(out_dir, "models"), exist_ok=True)
        log_path = os.path.join(out_dir, "log.jsonl")
        if os.path.exists(log_path) and os.path.getsize(log_path) > 0:
            raise SystemExit(f"error: {log_path} already holds a run; choose another --out")
        with open(os.path.join(out_dir, "config.json"), "w") as f:
            json.dump(config, f, indent=2, default=str)
        self._file = open(log_path, "a")

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def summarize(metrics: List[Dict[str, float]]) -> dict:
    names = list(metrics[0])
    row = {"robots": {m: [float(r[m]) for r in metrics] for m in names}}
    for m in names:
        values = row["robots"][m]
        row[f"{m}_mean"] = float(np.mean(values))
        row[f"{m}_min"] = float(np.min(values))
        row[f"{m}_max"] = float(np.max(values))
    return row


def consensus_error(vectors: List[torch.Tensor]) -> float:
    stack = torch.stack([v.double() for v in vectors])
    mean = stack.mean(0)
    rms = (stack - mean).pow(2).sum(1).mean().sqrt()
    return float(rms / mean.norm().clamp_min(1e-30))


class Progress:
    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit="round", dynamic_ncols=True)
            except ImportError:  # tqdm is an optional extra: fall back to one line per evaluation
                self.bar = None

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def show(self, row: dict, primary: str) -> None:
        text = f"{primary} {row[primary + '_mean']:.4f}  {row['bytes'] / 1e6:.1f} MB"
        if self.bar is not None:
            self.bar.set_postfix_str(text)
        else:
            print(f"round {row['round']:5d}  {text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def run(task: Task, argv: Optional[List[str]] = None) -> Optional[str]:
    """Parse flags, train, log. Returns the run directory on rank 0."""
    args = build_parser(task).parse_args(argv)
    if args.rounds < 1 or args.eval_every < 1:
        raise SystemExit("error: --rounds and --eval-every must be >= 1")
    opt_cfg = optimizer_config(task, args)
    centralized = args.algorithm == CENTRALIZED
    simulated = args.backend != "gloo"
    if simulated:
        if centralized:
            raise SystemExit("error: --algorithm centralized runs as one process; it takes no --backend sim")
        if not args.robots or args.robots < 1:
            raise SystemExit("error: --backend sim needs --robots N (N >= 1)")
        rank, n = 0, args.robots
    else:
        runtime.init()
        rank, n = runtime.rank(), runtime.world_size()
        if args.robots is not None and args.robots != n:
            raise SystemExit(f"error: --robots {args.robots} but torchrun started {n} processes")
        if centralized and n != 1:
            raise SystemExit(f"error: --algorithm centralized runs as one process (got {n}); start it with "
                             "python, not torchrun")
    cfg = {"task": task.name, **vars(args), "optimizer": opt_cfg, "world_size": n, "robots": n}
    seed_everything(args.seed)  # same seed on every rank: identical θ⁰ everywhere, as in the paper
    robot = task.team(cfg, n, vectorize=args.sim_batching == "vmap") if simulated else task.robot(cfg, rank, n)
    model = robot.model

    lr_final = opt_cfg.pop("lr_final", None)
    if centralized:
        inner = opt_cfg.get("inner", "adam")
        from .optimizer import INNER_OPTIMIZERS
        opt = INNER_OPTIMIZERS[inner](model.parameters(), lr=opt_cfg["lr"])
        graph = None
    else:
        graph = make_topology(args.topology, n, args.seed)
        network = SimNetwork(n) if simulated else None
        opt = DecentralizedOptimizer(model.parameters(), algorithm=args.algorithm, topology=graph,
                                     network=network, **opt_cfg)
    schedule = torch.optim.lr_scheduler.LambdaLR(opt, log_decay(opt_cfg["lr"], lr_final, args.rounds))
    cfg["optimizer"]["lr_final"] = lr_final
    cfg["graph"] = describe_graph(graph) if graph is not None else None
    cfg["data"] = robot.describe
    cfg["parameters"] = sum(p.numel() for p in model.parameters()) // (n if simulated else 1)
    cfg["versions"] = {"torch": torch.__version__, "python": platform.python_version()}
    cfg["label"] = args.label or (args.algorithm if centralized or args.topology == task.default_topology
                                  else f"{args.algorithm} ({args.topology})")

    # every rank must name the same run directory: rank 0's clock decides
    stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(runtime.broadcast_int(int(time.time()))))
    out_dir = args.out or os.path.join("runs", f"{task.name}-{args.algorithm}-{stamp}")
    log = progress = None
    if rank == 0:
        log = RunLog(out_dir, cfg)
        progress = Progress(args.rounds, enabled=not args.no_progress)
        print(f"[{task.name}] {args.algorithm}, {n} robot(s), {cfg['parameters']} parameters; data: "
              f"{robot.describe.get('source', '')}; run dir: {out_dir}", flush=True)

    start = time.perf_counter()
    steps = gradients = 0

    def evaluate(round_: int) -> bool:
        """Log one row (rank 0); True when --stop-at is reached (the same answer on every rank)."""
        model.eval()
        with torch.no_grad():
            metrics = robot.evaluate()
        model.train()
        local_rows = metrics if isinstance(metrics, list) else [metrics]
        if centralized:
            rows, vectors, traffic = local_rows, None, [(0, 0, 0)]
        else:
            names = list(task.metrics)
            local = torch.tensor([[row[m] for m in names] + list(t) for row, t in
                                  zip(local_rows, opt.local_traffic())], dtype=torch.float64)
            gathered = opt.gather(local if simulated else local[0])
            vectors = opt.gather(opt.flat.detach())
            if gathered is None:
                return bool(runtime.broadcast_int(0))
            rows = [dict(zip(names, g[:len(names)].tolist())) for g in gathered]
            traffic = [tuple(int(x) for x in g[len(names):].tolist()) for g in gathered]
        row = {"round": round_, "steps": steps, "gradient_evaluations": gradients,
               "bytes": sum(t[0] for t in traffic), "payload_bytes": sum(t[1] for t in traffic),
               "monitor_bytes": sum(t[2] for t in traffic), "wall_time": time.perf_counter() - start,
               "communication_seconds": 0.0 if centralized else opt.stats()["communication_seconds"],
               "consensus_error": 0.0 if vectors is None else consensus_error(vectors)}
        row.update(summarize(rows))
        log.append(row)
        progress.show(row, task.metrics[0])
        reached = False
        if args.stop_at is not None:
            mean = row[f"{task.metrics[0]}_mean"]
            reached = mean >= args.stop_at if task.higher_is_better else mean <= args.stop_at
        return bool(runtime.broadcast_int(int(reached))) if not (centralized or simulated) else reached

    def closure():
        opt.zero_grad()
        loss = robot.next_loss()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"rank {rank}, round {round_}: training loss is {float(loss)}")
        loss.backward()
        return loss

    round_, stopped = 0, False
    while round_ < args.rounds:
        if round_ % args.eval_every == 0 and evaluate(round_):
            stopped = True
            break
        # one communication round: the algorithm's local steps (one step for centralized)
        while True:
            opt.step(closure)  # the closure draws the next minibatch; CoCoL's fresh mode calls it again
            steps += 1
            gradients = steps if centralized else opt.gradient_evaluations
            if centralized or opt.round_completed:
                break
        round_ += 1
        schedule.step()
        if progress is not None:
            progress.update(1)
    if not stopped:
        evaluate(round_)

    models_dir = os.path.join(out_dir, "models")
    os.makedirs(models_dir, exist_ok=True)
    if simulated:
        for i in range(n):
            torch.save(robot.save(i), os.path.join(models_dir, f"robot{i}.pt"))
    else:
        torch.save(model.state_dict(), os.path.join(models_dir, f"robot{rank}.pt"))
    if rank == 0:
        progress.close()
        log.close()
        summary = {k: v for k, v in (opt.stats().items() if not centralized else [])
                   if k in ("round", "bytes_sent", "gradient_evaluations")}
        print(f"[{task.name}] done in {time.perf_counter() - start:.1f} s; this process: {summary}; log: "
              f"{os.path.join(out_dir, 'log.jsonl')}", flush=True)
    if not simulated:
        runtime.shutdown()
    return out_dir
