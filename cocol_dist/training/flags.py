"""The run's command line: the parser every example shares, the declaration of what each flag does to
a run's results, and the checks that need neither a process group nor data (`check_flags`)."""
from __future__ import annotations

import argparse
import math
import os
from typing import Any, Dict, List, Tuple

from .. import links, runtime, topology as topo
from ..algorithms import ALGORITHMS
from ..compression import CompressionError, check_spec
from ..errors import UsageError
from .optimizers import dry_run_optimizer
from .task import CENTRALIZED, Task

# Every flag of the runner and of the library's tasks, declared once: True when it changes the run's
# results (a resumed run must keep its value, and reports tell runs apart by it), False when it only
# says where, how fast or how verbosely the run goes. A flag missing here (a task of your own) counts
# as changing the results.
FLAG_CHANGES_RESULTS: Dict[str, bool] = {
    # the run
    "algorithm": True, "topology": True, "rounds": True, "seed": True, "backend": True, "sim_batching": True,
    "robots": True, "link_failure": True,
    "eval_every": False, "threads": False, "data_dir": False, "out": False, "label": False,
    "stop_at": False,  # where a run stops, not what it computes up to there
    "no_progress": False, "checkpoint_every": False, "resume": False, "timeout": False,
    "consensus_error": False,  # monitoring only
    # the link model: the training is the same, its simulated time is not
    "link_rate": True, "link_delay": True, "link_medium": True, "link_overhead": True, "link_file": True,
    "compute_time": True,
    # the optimizer and compression
    "lr": True, "lr_final": True, "local_steps": True, "mu": True, "rho": True, "rho_scaling": True,
    "outer_lr": True, "inner": True, "tracking_gradient": True, "compression": True, "error_feedback": True,
    "consensus_step": True,
    # mnist
    "split": True, "batch_size": True, "centralized_batch": True, "train_subset": True, "val_subset": True,
    "download": False, "no_download": False,
    # mapping
    "floorplan": True, "plan_seed": True, "plan_size": True, "trajectories": True, "scenario": True,
    "scans_per_robot": True, "points_per_segment": True, "window": True, "scans_per_round": True,
    "comm_radius": True, "val_scans": True, "border": True, "schedule_rounds": True, "device": True,
    "scan_cache": False,  # cached scans are the computed ones, bit for bit
    # marl
    "iterations": True, "episodes": True, "episode_steps": True, "epochs": True, "critic_lr": True, "envs": True,
    "world_sync": True, "log_every": False, "watch": False, "video": False,
}
# Flags that may change between a run and its resumption; any other difference is refused.
RESUMABLE_FLAGS = frozenset(name for name, changes in FLAG_CHANGES_RESULTS.items() if not changes)
# config.json entries that describe a run rather than configure it (derived from its flags and machine)
DESCRIPTIVE_KEYS = frozenset({"graph", "data", "versions"})
# Config keys reports ignore when they group runs into one setting: the flags that do not change results,
# the descriptive entries, and the seed (a setting's runs differ in it; reports aggregate over seeds).
NOT_DISTINGUISHING = RESUMABLE_FLAGS | DESCRIPTIVE_KEYS | {"seed"}


def launch_rank() -> int:
    """This process's rank, also before the process group exists (torchrun's RANK; 0 without torchrun)."""
    return runtime.rank() if runtime.is_initialized() else int(os.environ.get("RANK", "0") or 0)


def launch_world_size() -> int:
    """The number of gloo robots, also before the process group exists (torchrun's WORLD_SIZE)."""
    return runtime.world_size() if runtime.is_initialized() else int(os.environ.get("WORLD_SIZE", "1") or 1)


class HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Appends "(default: X)" only where it informs: not to a flag whose help states its default
    already, nor to one without a default value (None) or a switch (False)."""

    def _get_help_string(self, action):
        text = action.help or ""
        if "(default" in text or action.default is None or action.default is False:
            return text
        return super()._get_help_string(action)


class ArgumentParser(argparse.ArgumentParser):
    """A parser for robot processes: a bad flag raises `UsageError` (one line, which an entry point
    prints on rank 0 only), --help is printed by rank 0 only, not once per robot, and every float flag
    (of any group, added by anyone) must be finite."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.register("type", float, finite_float)  # argparse looks type=float up in this registry

    def error(self, message):
        raise UsageError(f"{message} (see {self.prog} --help)")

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


# The optimizer and compression groups: each flag is the optimizer keyword of the same name.
OPTIMIZER_GROUP = (
    ("lr", dict(type=float, help="initial local step size")),
    ("lr_final", dict(type=float, help="final step size of a log-linear decay over the rounds")),
    ("local_steps", dict(type=int, help="local steps T per round (cocol, dinno, kgt, dsgd; centralized: its "
                                        "steps per round)")),
    ("mu", dict(type=float, help="CoCoL proximal weight μ")),
    ("rho", dict(type=float, help="DiNNO initial penalty ρ")),
    ("rho_scaling", dict(type=float, help="DiNNO per-round growth of ρ")),
    ("outer_lr", dict(type=float, help="K-GT outer step α")),
    ("inner", dict(choices=["adam", "adamw", "sgd"], help="local optimizer")),
    ("tracking_gradient", dict(choices=["reuse", "fresh"],
                               help="CoCoL: reuse the first local gradient as ∇L(θᵏ⁺¹) (T grads/round) or draw a "
                                    "fresh one (T+1)")),
)
COMPRESSION_GROUP = (
    ("compression", dict(default=None, metavar="SPEC", type=compression_spec,
                         help="message encoding: none (float32), fp16, bf16, qsgd:BITS[:BUCKET], topk:FRACTION, "
                              "randk:FRACTION, sign[:BUCKET], paper (the reference's 16-bit QSGD), or per stream "
                              "STREAM=SPEC,... (e.g. theta=topk:0.05,y=qsgd:8). Default: none")),
    ("error_feedback", dict(action=argparse.BooleanOptionalAction, default=None,
                            help="public copies so biased compression converges exactly (default: on for lossy "
                                 "compressors except paper)")),
    ("consensus_step", dict(type=float, default=None,
                            help="error feedback's mixing step γ in (0, 1] (default: one suited to the "
                                 "compressor)")),
)
OPTIMIZER_FLAGS = tuple(name for name, _ in OPTIMIZER_GROUP + COMPRESSION_GROUP)


def build_parser(task: Task) -> argparse.ArgumentParser:
    p = ArgumentParser(prog=f"{task.name}.py", description=(task.__doc__ or "").strip(),
                       formatter_class=HelpFormatter)
    g = p.add_argument_group("run (shared by all examples)")
    g.add_argument("--algorithm", default="cocol", choices=sorted(ALGORITHMS) + [CENTRALIZED],
                   help="decentralized algorithm, or 'centralized': one process trains on the pooled data")
    topologies = {**topo.TOPOLOGIES, **task.topologies}  # the library's names (topology.from_name), the task's own
    g.add_argument("--topology", default=task.default_topology, choices=list(topologies),
                   help="; ".join(f"{name}: {text}" for name, text in topologies.items()))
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
                        "slow link that monitoring traffic can cost more than the training itself")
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
    for title, flags in (("optimizer (defaults: the paper codebase's values for this task and algorithm)",
                          OPTIMIZER_GROUP), ("compression (docs/algorithms.md#compression)", COMPRESSION_GROUP)):
        group = p.add_argument_group(title)
        for name, options in flags:
            group.add_argument("--" + name.replace("_", "-"), **options)
    k = p.add_argument_group("link model (--backend sim: what the run would take over a real radio link; "
                             "docs/links.md)")
    for link_flag, link_options in LINK_GROUP:
        k.add_argument("--" + link_flag.replace("_", "-"), **link_options)
    task.add_arguments(p.add_argument_group(f"{task.name}"))
    return p


LINK_GROUP: Tuple[Tuple[str, Dict[str, Any]], ...] = (
    ("link_rate", dict(nargs="+", default=None, metavar="RATE",
                       help="bit rate of every link, as tc writes it (1mbit, 500kbit, 10mbit; decimal). Several "
                            "rates price the same run on each: the first is simulated_time, all are in "
                            "simulated_times. Default: no link model")),
    ("link_delay", dict(default=None, metavar="DELAY",
                        help="one-way delay of every link (20ms, 0.1s); paid once per exchange. Default: 0")),
    ("link_medium", dict(default=None, choices=list(links.MEDIA),
                         help="unicast: a robot sends to its neighbours one after another; broadcast: one "
                              "transmission reaches them all. Default: unicast")),
    ("link_overhead", dict(type=float, default=None,
                           help="framing added on the air per counted byte, as a fraction (TCP/IP over "
                                "Ethernet: 0.046). Default: 0")),
    ("link_file", dict(default=None, metavar="JSON",
                       help="per-edge rates, delays and shared transmitters (format: docs/links.md); the flags "
                            "above override its defaults")),
    ("compute_time", dict(type=float, default=None, metavar="SECONDS",
                          help="a robot's seconds per round apart from the radio (local steps, encoding, per-"
                               "message software costs), e.g. its round time over a fast link (default: measured "
                               "here, the team's local-step time divided by the robots)")),
)


def link_models(args: argparse.Namespace) -> List[links.LinkModel]:
    """The link models the flags ask for (links.LinkError on a bad value)."""
    return links.models_from_flags(args.link_rate, args.link_delay, args.link_medium, args.link_overhead,
                                   args.link_file)


def check_link_flags(args: argparse.Namespace, n: int) -> None:
    """The link model prices a simulated team; refuse it elsewhere, and bad values, by name."""
    given = [f"--{name.replace('_', '-')}" for name, _ in LINK_GROUP if getattr(args, name) is not None]
    if given and (args.backend == "gloo" or args.algorithm == CENTRALIZED):
        raise UsageError(f"{', '.join(given)}: the link model prices a simulated team (--backend sim); a gloo "
                         "team runs over its real links (shape them with tc: benchmarks/weak_links.py)")
    if given and not (args.link_rate or args.link_file):
        raise UsageError(f"{', '.join(given)} without a link: give --link-rate RATE or --link-file JSON")
    if args.compute_time is not None and not args.compute_time >= 0:
        raise UsageError(f"--compute-time must be >= 0 seconds, got {args.compute_time:g}")
    try:
        for model in link_models(args):
            model.check_robots(n)
    except links.LinkError as exc:
        raise UsageError(str(exc)) from None


def optimizer_config(task: Task, args: argparse.Namespace) -> dict:
    """Task defaults for the algorithm, overridden by the flags the user gave; rejects flags the
    algorithm does not take (one clear line instead of a silently ignored value)."""
    algorithm = args.algorithm
    cfg = dict(task.algorithm_defaults(algorithm))
    compression = {name for name, _ in COMPRESSION_GROUP}  # every decentralized algorithm takes these
    cls = ALGORITHMS.get(algorithm)
    for key in OPTIMIZER_FLAGS:
        value = getattr(args, key)
        if value is None:
            continue
        if cls is None:  # centralized: its inner optimizer and steps per round
            takes = key in ("lr", "lr_final", "inner", "local_steps")
        else:
            takes = key in ("lr", "lr_final") or (key == "inner" and cls.default_inner is not None) or (
                key in cls.hyperparameters or key in cls.options or key in compression)
        if not takes:
            raise UsageError(f"--{key.replace('_', '-')} does not apply to --algorithm {algorithm}")
        cfg[key] = value
    return cfg


def team_size(args: argparse.Namespace) -> int:
    """The team the flags ask for: --robots with --backend sim, else the gloo processes (torchrun's WORLD_SIZE)."""
    return args.robots if args.backend != "gloo" else launch_world_size()


def default_label(task: Task, args: argparse.Namespace) -> str:
    """A run's legend name: its --label, else the algorithm (and the topology where not the task's own)."""
    if args.label:
        return args.label
    if args.algorithm == CENTRALIZED or args.topology == task.default_topology:
        return args.algorithm
    return f"{args.algorithm} ({args.topology})"


def check_flags(task: Task, args: argparse.Namespace) -> List[str]:
    """Every check that needs neither a process group nor data. Every rank runs it before the group
    starts, so bad flags stop all robots at once, the same way. Raises UsageError; returns warnings
    (for rank 0 to print)."""
    if args.rounds < 1 or args.eval_every < 1 or args.checkpoint_every < 0 or (
            args.threads is not None and args.threads < 1):
        raise UsageError("--rounds, --eval-every and --threads must be >= 1, --checkpoint-every >= 0")
    if not args.timeout > 0:
        raise UsageError(f"--timeout must be > 0 seconds, got {args.timeout:g}")
    centralized = args.algorithm == CENTRALIZED
    if args.backend != "gloo":
        if centralized:
            raise UsageError("--algorithm centralized runs as one process; it takes no --backend sim")
        if type(task).team is Task.team:  # a task offers the simulated backend by defining team()
            raise UsageError(f"the {task.name} task has no simulated-network version (it defines no team()); "
                             "start its robots with torchrun")
        if not args.robots or args.robots < 1:
            raise UsageError("--backend sim needs --robots N (N >= 1)")
    n = team_size(args)
    if args.backend == "gloo":
        if args.robots is not None and args.robots != n:
            raise UsageError(f"--robots {args.robots} but torchrun started {n} processes")
        if centralized and n != 1:
            raise UsageError(f"--algorithm centralized runs as one process (got {n}); start it "
                             "with python, not torchrun")
    check_link_flags(args, n)
    opt_cfg = optimizer_config(task, args)
    lr_final = opt_cfg.get("lr_final")
    if lr_final is not None and not lr_final > 0:
        raise UsageError(f"--lr-final must be > 0, got {lr_final:g}")
    warnings = list(task.check(args, n) or [])
    try:
        dry_run_optimizer(task, args, opt_cfg, n)
    except UsageError:
        raise
    except (ValueError, TypeError) as exc:  # the optimizer's and the topology's own argument errors
        raise UsageError(str(exc)) from None
    log = os.path.join(args.out, "log.jsonl") if args.out else None
    if log and not args.resume and os.path.isfile(log) and os.path.getsize(log) > 0:
        raise UsageError(f"{log} already holds a run; choose another --out or pass --resume")
    if n == 1 and not centralized:
        start = (f"torchrun --nproc_per_node N examples/{task.name}.py" if args.backend == "gloo"
                 else "--backend sim --robots N")
        warnings.insert(0, f"warning: a team of ONE robot: {args.algorithm} has no neighbour, sends 0 bytes and "
                           f"trains a single model alone. For a team, start N robots ({start}); for the "
                           f"pooled-data reference, pass --algorithm centralized")
    return warnings
