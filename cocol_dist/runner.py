"""One runner for every example: common flags, seeding, the training loop, evaluation cadence, the JSONL
log, progress and final models. An example supplies a `Task` (data, model, loss, metrics, defaults).

Run directory (`--out DIR`):
    config.json        the run's full configuration, data description and graph (written once)
    log.jsonl          one row per evaluation, appended by rank 0 and flushed, never rewritten
    models/robot{i}.pt each robot's final model state_dict

Log row: round, steps and gradient_evaluations (per robot), bytes / payload_bytes / monitor_bytes
(cumulative, summed over all robots), wall_time (at the evaluation's start), evaluation_seconds,
training_time (= wall_time − evaluation_seconds), compute_seconds and communication_seconds (per
robot, team mean), with a link model (--backend sim) simulated_time and simulated_times (cocol_dist.timing),
consensus_error, robots{metric: [per robot]} and <metric>_mean / _min / _max. Evaluation happens
before the round with that number runs (as in the paper's code), plus once after the last round.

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
import sys
import time
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional, Tuple

import numpy as np
import torch

from . import links, runtime, topology as topo
from .algorithms import ALGORITHMS
from .optimizer import DecentralizedOptimizer
from .compression import CompressionError, check_spec
from .simnet import SimNetwork
from .timing import RunTimer

CENTRALIZED = "centralized"
TOPOLOGIES = ("ring", "complete", "random")
USAGE_EXIT = 2  # exit code of every rank for bad input (flags, data, run directory), as argparse uses


def launch_rank() -> int:
    """This process's rank, also before the process group exists (torchrun's RANK; 0 without torchrun)."""
    return runtime.rank() if runtime.is_initialized() else int(os.environ.get("RANK", "0") or 0)


def launch_world_size() -> int:
    """The number of gloo robots, also before the process group exists (torchrun's WORLD_SIZE)."""
    return runtime.world_size() if runtime.is_initialized() else int(os.environ.get("WORLD_SIZE", "1") or 1)


@dataclass
class Robot:
    """What a task hands the runner for one robot."""
    model: torch.nn.Module
    next_loss: Callable[[], torch.Tensor]         # loss on this robot's next minibatch
    evaluate: Callable[[], Dict[str, float]]      # metrics of this robot's model on the validation set
    describe: Dict[str, object] = field(default_factory=dict)  # data facts for config.json
    save: Optional[Callable[[int], dict]] = None  # robot i's state_dict (a simulated team holds them all)
    state: Optional[Callable[[], dict]] = None      # data-order state for checkpoints (batch RNGs, positions)
    load_state: Optional[Callable[[dict], None]] = None
    # Called with the round number before the round's first local step: streaming tasks move the robot
    # and refresh its data window here, RL tasks collect a rollout. Tying it to rounds (not to batches
    # drawn) gives every algorithm the same data at the same round.
    begin_round: Optional[Callable[[int], None]] = None
    # Called with the round number after the round's last local step (e.g. collect the next rollout
    # with the updated policy, so the evaluation that follows sees it).
    end_round: Optional[Callable[[int], None]] = None
    # Extra fields for each log row, called on the rank that writes the log (rank 0): values every
    # rank would agree on, e.g. environment steps, graph facts.
    log_fields: Optional[Callable[[], Dict[str, object]]] = None
    # Parameter groups for the optimizer (e.g. an actor and a critic with their own lr); default: all
    # of model.parameters() in one group.
    param_groups: Optional[List[dict]] = None
    # Writes the task's inputs into the run directory (rank 0, once), e.g. a generated floor plan.
    write_files: Optional[Callable[[str], None]] = None


class Task:
    """Subclass per example: name, defaults, extra flags, and `robot(cfg, rank, n)`."""
    name = "task"
    metrics: tuple = ()                      # metric names evaluate() returns, the primary one first
    default_rounds: Optional[int] = 100       # None: the task derives it in configure()
    default_eval_every: Optional[int] = 20
    default_topology = "ring"
    higher_is_better = True                  # direction of the primary metric (for --stop-at)
    sim_batching = "loop"                    # measured faster than vmap for small CNNs on CPU

    topologies: tuple = ()                   # extra --topology choices this task builds itself

    def add_arguments(self, group: argparse._ArgumentGroup) -> None:
        """Add the task's own flags to its group of the run's parser."""

    def configure(self, args: argparse.Namespace) -> None:
        """Adjust or check the parsed flags before the run starts (e.g. derive --rounds from a task's
        own budget flag); raise SystemExit with a clear message for combinations the task refuses."""

    def check(self, args: argparse.Namespace, n: int) -> List[str]:
        """Check the flags against the team size n before any process group starts (no data loaded
        yet): raise SystemExit("error: …") for what the task refuses, return warnings for rank 0 to
        print (e.g. what a team of one means for the task's data split)."""
        return []

    def topology(self, cfg: dict, n: int):
        """The graph or `round -> graph` schedule for a --topology in `topologies` (e.g. a disk graph
        of the robots' positions that moves with them)."""
        raise NotImplementedError(f"the {self.name} task defines no topology {cfg['topology']!r}")

    def algorithm_defaults(self, algorithm: str) -> dict:
        """Optimizer keyword arguments for `algorithm` (lr, lr_final, local_steps, mu, ...)."""
        return {}

    def robot(self, cfg: dict, rank: int, n: int) -> Robot:
        raise NotImplementedError

    def team(self, cfg: dict, n: int, vectorize: bool = False) -> Robot:
        """All n robots in one process for the simulated network: a `StackedModel`, a loss that sums the
        robots' own losses, and an evaluate() returning one metrics dict per robot."""
        raise NotImplementedError(f"the {self.name} task has no simulated-network version")


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" only where it informs: not to a flag whose help states its default
    already, nor to one without a default value (None) or a switch (False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """A parser for robot processes: a bad flag raises SystemExit("error: …") (one line, which `main`
    prints on rank 0 only), --help is printed by rank 0 only, not once per robot, and every float flag
    (of any group, added by anyone) must be finite."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("type", float, finite_float)  # argparse looks type=float up in this registry

    def error(self, message):
        raise SystemExit(f"error: {message} (see {self.prog} --help)")

    def _print_message(self, message, file=None):
        if launch_rank() == 0:
            super()._print_message(message, file)


def compression_spec(text: str) -> str:
    """argparse type of --compression: a valid spec form (the algorithm's streams are checked later)."""
    try:
        return check_spec(text)
    except CompressionError as exc:
        raise argparse.ArgumentTypeError(str(exc).replace("--compression ", "")) from None


def finite_float(text: str) -> float:
    """argparse type of every float flag: a finite number (nan and inf are refused by name)."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"expected a finite number, got {text!r}")
    return value


def build_parser(task: Task) -> argparse.ArgumentParser:
    p = ArgumentParser(prog=f"{task.name}.py", description=(task.__doc__ or "").strip(),
                       formatter_class=HelpFormatter)
    g = p.add_argument_group("run (shared by all examples)")
    g.add_argument("--algorithm", default="cocol", choices=sorted(ALGORITHMS) + [CENTRALIZED],
                   help="decentralized algorithm, or 'centralized': one process trains on the pooled data")
    g.add_argument("--topology", default=task.default_topology, choices=TOPOLOGIES + tuple(task.topologies),
                   help="ring; complete; random = random geometric graph with algebraic connectivity 1 ± 0.01"
                        + "".join(f"; {name}: {text}" for name, text in getattr(task, "topology_help", {}).items()))
    g.add_argument("--rounds", type=int, default=task.default_rounds, help="communication rounds")
    g.add_argument("--eval-every", type=int, default=task.default_eval_every,
                   help="evaluate every this many rounds")
    g.add_argument("--seed", type=int, default=0, help="seed for model init, data order and random graphs")
    g.add_argument("--backend", default="gloo", choices=["gloo", "sim"],
                   help="gloo: one process per robot (start with torchrun); sim: all --robots in this process")
    g.add_argument("--sim-batching", default=task.sim_batching, choices=["loop", "vmap"],
                   help="sim: evaluate the robots' models one after another, or batched with torch.func.vmap")
    g.add_argument("--threads", type=int, default=None,
                   help="torch threads of this process (default: 1 per gloo robot, as robots share the machine; "
                        "torch's default for --backend sim). Pass 1 when other jobs share the cores: busy cores "
                        "make multi-threaded kernels of small models many times slower")
    g.add_argument("--robots", type=int, default=None,
                   help="team size for --backend sim (with gloo the team is torchrun's world size)")
    g.add_argument("--data-dir", default=None, help="directory with the task's data files")
    g.add_argument("--out", default=None, help="run directory (default: runs/<task>-<algorithm>-<time>)")
    g.add_argument("--label", default=None, help="legend name of this run in reports")
    g.add_argument("--stop-at", type=float, default=None,
                   help=f"stop after the evaluation where the mean {task.metrics[0] if task.metrics else 'metric'} "
                        "first reaches this value (bandwidth-to-target studies)")
    g.add_argument("--no-progress", action="store_true", help="no progress bar (rank 0 prints one line per evaluation)")
    g.add_argument("--consensus-error", action=argparse.BooleanOptionalAction, default=True,
                   help="gather every robot's model on rank 0 at each evaluation for the consensus error; over a "
                        "slow link that monitoring traffic costs more than training (and skews its timing)")
    f = p.add_argument_group("faults and restarts")
    f.add_argument("--checkpoint-every", type=int, default=0,
                   help="every K rounds each robot saves model, optimizer, RNG and log position (0: never)")
    f.add_argument("--resume", action="store_true",
                   help="continue from the last checkpoint common to all robots (start fresh if none); pair with "
                        "torchrun --max-restarts")
    f.add_argument("--timeout", type=float, default=runtime.DEFAULT_TIMEOUT_S,
                   help="seconds a robot waits for a neighbour before failing with an error naming it")
    f.add_argument("--link-failure", type=float, default=0.0,
                   help="drop each edge independently with this probability every round (seeded, the same on "
                        "all robots; weights recomputed on the surviving graph)")
    h = p.add_argument_group("optimizer (defaults: the paper codebase's values for this task and algorithm)")
    h.add_argument("--lr", type=float, help="initial local step size")
    h.add_argument("--lr-final", type=float, help="final step size of a log-linear decay over the rounds")
    h.add_argument("--local-steps", type=int,
                   help="local steps T per round (cocol, dinno, kgt, dsgd; centralized: its steps per round)")
    h.add_argument("--mu", type=float, help="CoCoL proximal weight μ")
    h.add_argument("--rho", type=float, help="DiNNO initial penalty ρ")
    h.add_argument("--rho-scaling", type=float, help="DiNNO per-round growth of ρ")
    h.add_argument("--outer-lr", type=float, help="K-GT outer step α")
    h.add_argument("--inner", choices=["adam", "adamw", "sgd"], help="local optimizer")
    h.add_argument("--tracking-gradient", choices=["reuse", "fresh"],
                   help="CoCoL: reuse the first local gradient as ∇L(θᵏ⁺¹) (T grads/round) or draw a fresh one (T+1)")
    c = p.add_argument_group("compression (docs/algorithms.md#compression)")
    c.add_argument("--compression", default=None, metavar="SPEC", type=compression_spec,
                   help="message encoding: none (float32), fp16, bf16, qsgd:BITS[:BUCKET], topk:FRACTION, "
                        "randk:FRACTION, sign[:BUCKET], paper (the reference's 16-bit QSGD), or per stream "
                        "STREAM=SPEC,... (e.g. theta=topk:0.05,y=qsgd:8). Default: none")
    c.add_argument("--error-feedback", action=argparse.BooleanOptionalAction, default=None,
                   help="public copies so biased compression converges exactly (default: on for lossy "
                        "compressors except paper)")
    c.add_argument("--consensus-step", type=float, default=None,
                   help="error feedback's mixing step γ in (0, 1] (default: one suited to the compressor)")
    k = p.add_argument_group("link model (--backend sim: what the run would take over a real radio link; "
                             "docs/results/weak_links.md)")
    k.add_argument("--link-rate", nargs="+", default=None, metavar="RATE",
                   help="bit rate of every link, as tc writes it (1mbit, 500kbit, 10mbit; decimal). Several "
                        "rates price the same run on each: the first is simulated_time, all are in "
                        "simulated_times. Default: no link model")
    k.add_argument("--link-delay", default=None, metavar="DELAY",
                   help="one-way delay of every link (20ms, 0.1s); paid once per exchange. Default: 0")
    k.add_argument("--link-medium", default=None, choices=list(links.MEDIA),
                   help="unicast: a robot sends to its neighbours one after another; broadcast: one "
                        "transmission reaches them all. Default: unicast")
    k.add_argument("--link-overhead", type=float, default=None,
                   help="framing added on the air per counted byte, as a fraction (TCP/IP over Ethernet: "
                        "0.046). Default: 0")
    k.add_argument("--link-file", default=None, metavar="JSON",
                   help="per-edge rates, delays and shared transmitters (format: cocol_dist.links."
                        "LinkModel.from_file); the flags above override its defaults")
    k.add_argument("--compute-time", type=float, default=None, metavar="SECONDS",
                   help="seconds of local work per robot and round on the robots' own hardware (default: "
                        "measured here, the team's local-step time divided by the robots)")
    task.add_arguments(p.add_argument_group(f"{task.name}"))
    return p


_LINK_FLAGS = ("link_rate", "link_delay", "link_medium", "link_overhead", "link_file", "compute_time")


def link_models(args: argparse.Namespace) -> List[links.LinkModel]:
    """The link models the flags ask for (links.LinkError on a bad value)."""
    return links.models_from_flags(args.link_rate, args.link_delay, args.link_medium, args.link_overhead,
                                   args.link_file)


_COMPRESSION_FLAGS = ("compression", "error_feedback", "consensus_step")  # every decentralized algorithm
# the flags of the optimizer and compression groups; each is the optimizer's keyword of the same name
_OPTIMIZER_FLAGS = ("lr", "lr_final", "local_steps", "mu", "rho", "rho_scaling", "outer_lr", "inner",
                    "tracking_gradient") + _COMPRESSION_FLAGS


def optimizer_config(task: Task, args: argparse.Namespace) -> dict:
    """Task defaults for the algorithm, overridden by the flags the user gave; rejects flags the
    algorithm does not take (one clear line instead of a silently ignored value)."""
    algorithm = args.algorithm
    cfg = dict(task.algorithm_defaults(algorithm))
    for key in _OPTIMIZER_FLAGS:
        value = getattr(args, key)
        if value is None:
            continue
        cls = ALGORITHMS.get(algorithm)
        takes = key in ("lr", "lr_final") or (key in ("inner", "local_steps") and cls is None) or (
            key == "inner" and cls is not None and cls.default_inner) or (
            cls is not None and (key in cls.hyperparameters or key in cls.options or key in _COMPRESSION_FLAGS))
        if not takes:
            raise SystemExit(f"error: --{key.replace('_', '-')} does not apply to --algorithm {algorithm}")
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
    schedule = topo.as_schedule(graph)
    if schedule.time_varying:  # the graph of each round follows from the schedule; describe the first
        return {"time_varying": True, "schedule": repr(schedule), "round0": describe_graph(schedule(0))}
    graph = schedule(0)
    return {"nodes": graph.number_of_nodes(), "edges": sorted([sorted(e) for e in graph.edges()]),
            "algebraic_connectivity": topo.algebraic_connectivity(graph)}


def team_size(args: argparse.Namespace) -> int:
    """The team the flags ask for: --robots with --backend sim, else the gloo processes (torchrun's WORLD_SIZE)."""
    return args.robots if args.backend != "gloo" else launch_world_size()


def check_flags(task: Task, args: argparse.Namespace) -> List[str]:
    """Every check that needs neither a process group nor data. Every rank runs it before the group
    starts, so bad flags stop all robots at once, the same way. Raises SystemExit("error: …");
    returns warnings (for rank 0 to print)."""
    if args.rounds < 1 or args.eval_every < 1 or args.checkpoint_every < 0 or (
            args.threads is not None and args.threads < 1):
        raise SystemExit("error: --rounds, --eval-every and --threads must be >= 1, --checkpoint-every >= 0")
    if not args.timeout > 0:
        raise SystemExit(f"error: --timeout must be > 0 seconds, got {args.timeout:g}")
    centralized = args.algorithm == CENTRALIZED
    if args.backend != "gloo":
        if centralized:
            raise SystemExit("error: --algorithm centralized runs as one process; it takes no --backend sim")
        if not args.robots or args.robots < 1:
            raise SystemExit("error: --backend sim needs --robots N (N >= 1)")
    n = team_size(args)
    if args.backend == "gloo":
        if args.robots is not None and args.robots != n:
            raise SystemExit(f"error: --robots {args.robots} but torchrun started {n} processes")
        if centralized and n != 1:
            raise SystemExit(f"error: --algorithm centralized runs as one process (got {n}); start it "
                             "with python, not torchrun")
    given = [f"--{k.replace('_', '-')}" for k in _LINK_FLAGS if getattr(args, k) is not None]
    if given and (args.backend == "gloo" or centralized):
        raise SystemExit(f"error: {', '.join(given)}: the link model prices a simulated team (--backend sim); "
                         "a gloo team runs over its real links (shape them with tc: benchmarks/weak_links.py)")
    if given and not (args.link_rate or args.link_file):
        raise SystemExit(f"error: {', '.join(given)} without a link: give --link-rate RATE or --link-file JSON")
    if args.compute_time is not None and not (args.compute_time >= 0 and math.isfinite(args.compute_time)):
        raise SystemExit(f"error: --compute-time must be >= 0 seconds, got {args.compute_time:g}")
    try:
        for model in link_models(args):
            model.check_robots(n)
    except links.LinkError as exc:
        raise SystemExit(f"error: {exc}") from None
    opt_cfg = optimizer_config(task, args)
    lr_final = opt_cfg.get("lr_final")
    if lr_final is not None and not lr_final > 0:
        raise SystemExit(f"error: --lr-final must be > 0, got {lr_final:g}")
    warnings = list(task.check(args, n) or [])
    try:
        _dry_run_optimizer(task, args, dict(opt_cfg), n)
    except (ValueError, TypeError) as exc:  # the optimizer's and the topology's own argument errors
        raise SystemExit(f"error: {exc}") from None
    log = os.path.join(args.out, "log.jsonl") if args.out else None
    if log and not args.resume and os.path.isfile(log) and os.path.getsize(log) > 0:
        raise SystemExit(f"error: {log} already holds a run; choose another --out or pass --resume")
    if n == 1 and not centralized:
        start = (f"torchrun --nproc_per_node N examples/{task.name}.py" if args.backend == "gloo"
                 else "--backend sim --robots N")
        warnings.insert(0, f"warning: a team of ONE robot: {args.algorithm} has no neighbour, sends 0 bytes and "
                           f"trains a single model alone. For a team, start N robots ({start}); for the "
                           f"pooled-data reference, pass --algorithm centralized")
    return warnings


def _dry_run_optimizer(task: Task, args: argparse.Namespace, opt_cfg: dict, n: int) -> None:
    """Build the run's topology and optimizer for a stand-in model (one entry per robot, on a simulated
    network of n robots), so that the optimizer's own argument checks (lr > 0, μ ≥ 0, local_steps ≥ 1,
    and any option a newer optimizer adds) refuse a bad flag before any robot starts, with the same
    message. A topology the task builds itself is stood in for by the complete graph."""
    opt_cfg.pop("lr_final", None)
    if args.algorithm == CENTRALIZED:
        lr, steps = opt_cfg.get("lr"), opt_cfg.get("local_steps", 1)
        if not isinstance(lr, (int, float)) or not lr > 0:
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        if int(steps) != steps or steps < 1:
            raise ValueError(f"--local-steps must be an integer >= 1, got {steps!r}")
        return
    graph = topo.complete(n) if args.topology in task.topologies else make_topology(args.topology, n, args.seed)
    topology = topo.unreliable(graph, args.link_failure, args.seed) if args.link_failure else graph
    DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(n, 1))], algorithm=args.algorithm, topology=topology,
                           network=SimNetwork(n), **opt_cfg)


class RunLog:
    """Rank 0's writer: config once, then one appended, flushed JSONL row per evaluation.
    On resume the log is cut back to the checkpoint's position, so no row is duplicated or lost."""

    def __init__(self, out_dir: str, config: dict, resume_offset: Optional[int] = None):
        self.out_dir = out_dir
        os.makedirs(os.path.join(out_dir, "models"), exist_ok=True)
        self.path = os.path.join(out_dir, "log.jsonl")
        config_path = os.path.join(out_dir, "config.json")
        if resume_offset is None and os.path.exists(self.path) and os.path.getsize(self.path) > 0:
            raise SystemExit(f"error: {self.path} already holds a run; choose another --out or pass --resume")
        if resume_offset and os.path.exists(self.path):
            os.truncate(self.path, resume_offset)
        elif resume_offset is not None and os.path.exists(self.path):  # resumed before any checkpoint
            os.truncate(self.path, 0)
        if not resume_offset or not os.path.exists(config_path):
            with open(config_path, "w") as f:
                json.dump(config, f, indent=2, default=str)
        self._file = open(self.path, "a")

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def position(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


# Flags that may change between a run and its resumption; any other difference is refused.
_RESUMABLE_FLAGS = {"out", "resume", "label", "no_progress", "consensus_error", "threads", "eval_every", "stop_at",
                    "checkpoint_every", "timeout", "data_dir", "download", "no_download"}


class Checkpoints:
    """checkpoints/<robot>/round<r>.pt, written atomically (write, then rename), the last two kept."""

    keep = 2

    def __init__(self, out_dir: str, name: str):
        self.dir = os.path.join(out_dir, "checkpoints", name)

    def rounds(self) -> List[int]:
        if not os.path.isdir(self.dir):
            return []
        return sorted(int(f[5:-3]) for f in os.listdir(self.dir) if f.startswith("round") and f.endswith(".pt"))

    def path(self, round_: int) -> str:
        return os.path.join(self.dir, f"round{round_}.pt")

    def save(self, round_: int, state: dict) -> None:
        os.makedirs(self.dir, exist_ok=True)
        tmp = self.path(round_) + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.path(round_))  # a crash mid-write leaves no half checkpoint behind
        for old in self.rounds()[:-self.keep]:
            os.remove(self.path(old))

    def load(self, round_: int) -> dict:
        try:
            return torch.load(self.path(round_), weights_only=False)  # our own file, not a peer's message
        except FileNotFoundError:
            raise SystemExit(f"error: {self.path(round_)} is missing: the robots have no common checkpoint "
                             f"(available here: {self.rounds()})") from None


def resumable_config(cfg: dict) -> dict:
    return json.loads(json.dumps({k: v for k, v in cfg.items() if k not in _RESUMABLE_FLAGS}, default=str))


def summarize(metrics: List[Dict[str, float]]) -> dict:
    per_robot = {m: [float(r[m]) for r in metrics] for m in metrics[0]}
    row: Dict[str, object] = {"robots": per_robot}
    for m, values in per_robot.items():
        row[f"{m}_mean"] = float(np.mean(values))
        row[f"{m}_min"] = float(np.min(values))
        row[f"{m}_max"] = float(np.max(values))
    return row


def consensus_error(vectors: List[torch.Tensor]) -> float:
    stack = torch.stack([v.double() for v in vectors])
    mean = stack.mean(0)
    rms = (stack - mean).pow(2).sum(1).mean().sqrt()
    return float(rms / mean.norm().clamp_min(1e-30))


def _broadcast_text(text: str, src: int) -> str:
    """Rank src's text on every rank, as raw UTF-8 bytes (nothing received from a peer is unpickled)."""
    import torch.distributed as dist
    size = runtime.broadcast_int(len(text.encode()), src)
    if size == 0:
        return ""
    buf = torch.zeros(size, dtype=torch.uint8)
    if dist.get_rank() == src:
        buf.copy_(torch.frombuffer(bytearray(text.encode()), dtype=torch.uint8))
    dist.broadcast(buf, src)
    return bytes(buf.tolist()).decode(errors="replace")


def final_summary(row: dict, task: Task) -> str:
    """The figures a run is for, from its last log row: the primary metric over the robots' final
    models (mean and worst robot) and the megabytes all robots sent."""
    primary = task.metrics[0]
    values = row["robots"][primary]
    worst = "min" if task.higher_is_better else "max"
    metric = (f"{primary} {row[primary + '_mean']:.4f}" if len(values) == 1 else
              f"{primary} mean {row[primary + '_mean']:.4f}, {worst} {row[f'{primary}_{worst}']:.4f} "
              f"over {len(values)} robots")
    return (f"round {row['round']}, {metric}; {row['bytes'] / 1e6:.2f} MB sent by all robots "
            f"(+ {row['monitor_bytes'] / 1e6:.2f} MB of monitoring)")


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


class Session:
    """One run of a task: setup, then rounds of training with evaluations, checkpoints and the log."""

    def __init__(self, task: Task, args: argparse.Namespace):
        self.task, self.args = task, args
        task.configure(args)
        self.warnings = check_flags(task, args)  # before the group starts: bad flags stop every rank at once
        self.opt_cfg = optimizer_config(task, args)
        self.centralized = args.algorithm == CENTRALIZED
        self.simulated = args.backend != "gloo"
        self._join_team()
        if self.rank == 0:
            for warning in self.warnings:
                print(warning, file=sys.stderr, flush=True)
        self.cfg = {"task": task.name, **vars(args), "optimizer": dict(self.opt_cfg), "world_size": self.n,
                    "robots": self.n}
        seed_everything(args.seed)  # same seed on every rank: identical θ⁰ everywhere, as in the paper
        self.robot = self._together(
            lambda: task.team(self.cfg, self.n, vectorize=args.sim_batching == "vmap") if self.simulated
            else task.robot(self.cfg, self.rank, self.n))
        self.model = self.robot.model
        self._together(self._build_optimizer)
        self._describe()
        # every rank must name the same run directory: rank 0's clock decides
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(runtime.broadcast_int(int(time.time()))))
        self.out_dir = args.out or os.path.join("runs", f"{task.name}-{args.algorithm}-{stamp}")
        self.checkpoints = Checkpoints(self.out_dir, "team" if self.simulated else f"robot{self.rank}")
        self.round = self.steps = self.gradients = 0
        self.elapsed_before = 0.0
        self.timer = RunTimer(self.n if self.simulated else 1, link_models(args), args.compute_time)
        if self.timer.clocks:
            self.cfg["links"] = [clock.model.describe() for clock in self.timer.clocks.values()]
        resume_offset = self._together(self._resume) if args.resume else None
        self.log: Optional[RunLog] = None  # rank 0 writes the log and shows the progress
        self.progress: Optional[Progress] = None
        self._together(lambda: self._open_log(resume_offset))
        if self.rank == 0:
            self.progress = Progress(args.rounds, enabled=not args.no_progress)
            self.progress.update(self.round)
            print(f"[{task.name}] {args.algorithm}, {self.n} robot(s), {self.cfg['parameters']} parameters; data: "
                  f"{self.robot.describe.get('source', '')}; run dir: {self.out_dir}"
                  + (f"; resumed at round {self.round}" if self.round else ""), flush=True)
        self.start = time.perf_counter() - self.elapsed_before

    def _open_log(self, resume_offset: Optional[int]) -> None:
        if self.rank == 0:
            self.log = RunLog(self.out_dir, self.cfg, resume_offset)
            if self.robot.write_files is not None:
                self.robot.write_files(self.out_dir)

    def _together(self, step: Callable):
        """Run a setup step on every rank and let all of them learn whether it failed anywhere. A
        SystemExit("error: …") on some rank (missing data, a checkpoint of another run) stops every rank
        with the message of the lowest failing rank: the team ends at once with one line, instead of the
        others waiting for a robot that has left. Another exception is re-raised where it happened (with
        its traceback); the other ranks stop with a line naming that rank."""
        message: str = ""
        error: Optional[BaseException] = None
        try:
            result = step()
        except SystemExit as exc:
            if not isinstance(exc.code, str):
                raise
            result, message, error = None, exc.code, exc
        except Exception as exc:
            result, message, error = None, f"error: rank {self.rank} failed during setup: {type(exc).__name__}: " \
                                           f"{str(exc).splitlines()[0] if str(exc) else ''}", exc
        if self.simulated or self.n == 1:
            if error is not None:
                raise error
            return result
        first = runtime.allreduce_min_int(self.rank if error is not None else self.n)
        if first == self.n:
            return result
        if self.rank == first and error is not None and not isinstance(error, SystemExit):
            _broadcast_text(message, first)
            raise error
        raise SystemExit(_broadcast_text(message if self.rank == first else "", first)) from None

    def _join_team(self):
        args = self.args  # the team's size and kind were checked against the flags in check_flags
        if self.simulated:
            self.rank, self.n = 0, args.robots
            if args.threads:
                torch.set_num_threads(args.threads)
            return
        runtime.init(timeout=args.timeout, threads=args.threads or 1)
        self.rank, self.n = runtime.rank(), runtime.world_size()

    def _build_optimizer(self):
        args, opt_cfg = self.args, dict(self.opt_cfg)
        lr_final = opt_cfg.pop("lr_final", None)
        self.graph = None
        if self.centralized:
            # steps of the one model per round (a task may match the decentralized runs' local steps)
            self.centralized_steps = int(opt_cfg.pop("local_steps", 1))
            from .optimizer import INNER_OPTIMIZERS
            self.opt = INNER_OPTIMIZERS[opt_cfg.get("inner", "adam")](self._params(), lr=opt_cfg["lr"])
        else:
            try:
                self.graph = (self.task.topology(self.cfg, self.n) if args.topology in self.task.topologies
                              else make_topology(args.topology, self.n, args.seed))
                topology = self.graph if not args.link_failure else topo.unreliable(self.graph, args.link_failure,
                                                                                     args.seed)
                self.opt = DecentralizedOptimizer(self._params(), algorithm=args.algorithm, topology=topology,
                                                  network=SimNetwork(self.n) if self.simulated else None, **opt_cfg)
            except (ValueError, TypeError) as exc:  # TopologyError, and the optimizer's own argument errors
                raise SystemExit(f"error: {exc}") from None
        self.schedule = torch.optim.lr_scheduler.LambdaLR(self.opt, log_decay(opt_cfg["lr"], lr_final, args.rounds))
        self.cfg["optimizer"]["lr_final"] = lr_final
        if not self.centralized:  # what the compression defaults resolved to, for the record
            self.cfg["optimizer"].update(compression=self.opt.compression, error_feedback=self.opt.error_feedback,
                                         consensus_step=self.opt.consensus_step)

    def _params(self):
        if self.robot.param_groups is None:
            return self.model.parameters()
        return [dict(g) for g in self.robot.param_groups]

    def _describe(self):
        cfg, args = self.cfg, self.args
        cfg["graph"] = describe_graph(self.graph) if self.graph is not None else None
        cfg["data"] = self.robot.describe
        cfg["parameters"] = sum(p.numel() for p in self.model.parameters()) // (self.n if self.simulated else 1)
        cfg["versions"] = {"torch": torch.__version__, "python": platform.python_version()}
        cfg["label"] = args.label or (args.algorithm if self.centralized or args.topology == self.task.default_topology
                                      else f"{args.algorithm} ({args.topology})")

    # -- checkpoints --------------------------------------------------------------------------------
    def _state(self) -> dict:
        return {"config": resumable_config(self.cfg), "round": self.round, "steps": self.steps,
                "gradients": self.gradients, "elapsed": time.perf_counter() - self.start,
                "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "schedule": self.schedule.state_dict(),
                "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
                "task": self.robot.state() if self.robot.state else None, "timer": self.timer.state_dict(),
                "log_offset": self.log.position() if self.log is not None else None}

    def _save_checkpoint(self) -> None:
        self.checkpoints.save(self.round, self._state())

    def _resume(self) -> Optional[int]:
        """Load the last checkpoint every robot has; returns rank 0's log position (None: fresh start)."""
        mine = self.checkpoints.rounds()
        latest = mine[-1] if mine else -1
        common = latest if self.simulated else runtime.allreduce_min_int(latest)
        if common < 0:
            return 0 if self.rank == 0 else None  # nothing saved yet: start over, cutting any partial log
        state = self.checkpoints.load(common)
        mine_cfg, theirs = resumable_config(self.cfg), state["config"]
        if theirs != mine_cfg:
            diff = sorted(k for k in set(mine_cfg) | set(theirs) if mine_cfg.get(k) != theirs.get(k))
            raise SystemExit(f"error: {self.checkpoints.path(common)} was written by a run with another "
                             f"configuration (differs in: {', '.join(diff)}); use a new --out")
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])
        self.schedule.load_state_dict(state["schedule"])
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
        if self.robot.load_state and state["task"] is not None:
            self.robot.load_state(state["task"])
        self.round, self.steps, self.gradients = state["round"], state["steps"], state["gradients"]
        if "timer" in state:  # checkpoints before the timer existed resume with the time counters at 0
            self.timer.load_state_dict(state["timer"])
        self.elapsed_before = state["elapsed"]
        return state["log_offset"]

    # -- evaluation and training --------------------------------------------------------------------
    def evaluate(self) -> bool:
        """Log one row (rank 0); True when --stop-at is reached (the same answer on every rank)."""
        wall_time = time.perf_counter() - self.start  # before this evaluation: its cost is not training
        with self.timer.evaluating():
            return self._evaluate(wall_time)

    def _evaluate(self, wall_time: float) -> bool:
        task, opt = self.task, self.opt
        self.model.eval()
        with torch.no_grad():
            metrics = self.robot.evaluate()
        self.model.train()
        local_rows = metrics if isinstance(metrics, list) else [metrics]
        traffic: List[Tuple[int, ...]]
        if self.centralized:
            rows, vectors, traffic = [{m: r[m] for m in task.metrics} for r in local_rows], None, [(0, 0, 0)]
            robot_seconds = {"communication_seconds": 0.0}
        else:
            names = list(task.metrics)
            # per robot: its metrics, its seconds of compute and of communication, its traffic
            seconds = [self.timer.compute_seconds, opt.stats()["communication_seconds"] / len(local_rows)]
            local = torch.tensor([[row[m] for m in names] + seconds + list(t) for row, t in
                                  zip(local_rows, opt.local_traffic())], dtype=torch.float64)
            gathered = opt.gather(local if self.simulated else local[0])
            vectors = opt.gather(opt.flat.detach()) if self.args.consensus_error else None
            if gathered is None:
                return bool(runtime.broadcast_int(0))
            rows = [dict(zip(names, g[:len(names)].tolist())) for g in gathered]
            robot_seconds = {"compute_seconds": sum(float(g[len(names)]) for g in gathered) / len(gathered),
                             "communication_seconds": sum(float(g[len(names) + 1]) for g in gathered) / len(gathered)}
            traffic = [tuple(int(x) for x in g[len(names) + 2:].tolist()) for g in gathered]
        sent, raw = sum(t[0] for t in traffic), sum(t[3] if len(t) > 3 else t[0] for t in traffic)
        row = {"round": self.round, "steps": self.steps, "gradient_evaluations": self.gradients,
               "bytes": sum(t[0] for t in traffic), "payload_bytes": sum(t[1] for t in traffic),
               "monitor_bytes": sum(t[2] for t in traffic),
               "uncompressed_bytes": raw, "compression_ratio": raw / sent if sent else 1.0,
               **self.timer.fields(wall_time, robot_seconds),
               **({"consensus_error": 0.0 if vectors is None else consensus_error(vectors)}
                  if self.args.consensus_error else {})}
        if self.robot.log_fields is not None:
            row.update(self.robot.log_fields())
        row.update(summarize(rows))
        assert self.log is not None and self.progress is not None  # rank 0: the others returned above
        self.log.append(row)
        self.last_row = row
        self.progress.show(row, task.metrics[0])
        reached = False
        if self.args.stop_at is not None:
            mean = row[f"{task.metrics[0]}_mean"]
            reached = mean >= self.args.stop_at if task.higher_is_better else mean <= self.args.stop_at
        return bool(runtime.broadcast_int(int(reached))) if not (self.centralized or self.simulated) else reached

    def closure(self):
        self.opt.zero_grad()
        loss = self.robot.next_loss()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"rank {self.rank}, round {self.round}: training loss is {float(loss.detach())}")
        loss.backward()
        return loss

    def train_round(self) -> None:
        """One communication round: the algorithm's local steps (centralized: its `local_steps`, default 1)."""
        if self.robot.begin_round is not None:
            self.robot.begin_round(self.round)
        with self.timer.training_round(self.opt):
            while True:
                self.opt.step(self.closure)  # the closure draws the next minibatch; CoCoL's fresh mode calls it again
                self.steps += 1
                self.gradients = self.steps if self.centralized else self.opt.gradient_evaluations
                if (self.centralized and self.steps % self.centralized_steps == 0) or (
                        not self.centralized and self.opt.round_completed):
                    break
        if self.robot.end_round is not None:
            self.robot.end_round(self.round)
        self.round += 1
        self.schedule.step()
        if self.progress is not None:
            self.progress.update(1)

    def run(self) -> str:
        args, resumed_at = self.args, self.round
        stopped = False
        while self.round < args.rounds:
            if self.round % args.eval_every == 0 and not (self.round == resumed_at and resumed_at > 0):
                if self.evaluate():
                    stopped = True
                    break
            if args.checkpoint_every and self.round % args.checkpoint_every == 0 and self.round > resumed_at:
                self._save_checkpoint()
            self.train_round()
        if not stopped:
            self.evaluate()
        self._finish()
        return self.out_dir

    def _finish(self) -> None:
        models_dir = os.path.join(self.out_dir, "models")
        os.makedirs(models_dir, exist_ok=True)
        if self.simulated:
            for i in range(self.n):
                torch.save(self.robot.save(i), os.path.join(models_dir, f"robot{i}.pt"))
        else:
            torch.save(self.model.state_dict(), os.path.join(models_dir, f"robot{self.rank}.pt"))
        if self.rank == 0:
            assert self.log is not None and self.progress is not None
            self.progress.close()
            self.log.close()
            print(f"[{self.task.name}] done in {time.perf_counter() - self.start:.1f} s: "
                  f"{final_summary(self.last_row, self.task)}; log: {self.log.path}", flush=True)
        if not self.simulated:
            runtime.shutdown()


def run(task: Task, argv: Optional[List[str]] = None) -> str:
    """Parse flags, train, log. Returns the run directory. Bad input raises SystemExit("error: …")."""
    return Session(task, build_parser(task).parse_args(argv)).run()


def main(task: Task, argv: Optional[List[str]] = None) -> str:
    """Entry point of an example script: `run`, with its errors turned into exit codes.

    Bad input (flags, checked before any process group starts; data, checkpoints and the run
    directory, which every rank learns of together) prints one line on rank 0 only and ends every
    rank with exit code 2, the usage error code. A fault during training (a neighbour that stops
    answering, a wrong message, a non-finite value) prints one line on the robot it hit, naming its
    rank and round, and exits 1. Anything else keeps its traceback."""
    from .network import CommunicationError
    try:
        session = Session(task, build_parser(task).parse_args(argv))
    except SystemExit as exc:
        if not isinstance(exc.code, str):  # --help (0), a task's own exit code
            raise
        if launch_rank() == 0:
            print(exc.code, file=sys.stderr, flush=True)
        runtime.shutdown()  # after a setup error every rank is here: leave the group together
        raise SystemExit(USAGE_EXIT) from None
    try:
        return session.run()
    except (CommunicationError, FloatingPointError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
