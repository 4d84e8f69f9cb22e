"""Neural implicit mapping (paper §V-B, experiment-spec §4): robots drive closed loops through a
building, scan it with a 2D lidar and learn one occupancy field f(x, y) → (0, 1) together, talking
only to the robots within radio range.

What each robot sees, round by round:
- Its path is interpolated from waypoints and one lidar scan (20 beams × 25 points, labels {0, 1})
  is taken at every interpolated pose, once, at start-up, and cached on disk (--scan-cache, keyed by the
  plan, the poses and the lidar settings), so later runs on the same plan and paths skip the lidar.
- A --floorplan image gets the paper's border (--border; 30 px on its 2167 px plan, scaled).
- Motion is tied to rounds: at round k the robot stands at pose p(k) = (W − 1 + k·s) mod M (s =
  --scans-per-round, M poses on its loop) and trains only on the latest W scans (--window), a sliding
  window along its path. Every algorithm therefore sees the same data at the same round, however many
  batches it draws per round (the paper's code moved robots per batch consumed, so DiNNO and K-GT,
  with 5 batches a round, travelled 2.5 times as fast as CoCoL with 2 and 5 times as fast as DSGT;
  experiment-spec §4.4).
- The graph of round k is the disk graph of the robots' positions at p(k) with radius --comm-radius
  (a fraction of the map diagonal); every rank computes all robots' positions from the same files,
  so all ranks agree on it without talking (the message header's graph hash checks that they do).
  Rounds with a disconnected graph are allowed and counted in the log (`disconnected_rounds`).

Speed: on a CPU a round is the robots' forward/backward passes (compute-bound: --sim-batching vmap is
slower than the default loop at the paper's 12,500-point batches, docs/results/mapping.md); evaluation
takes every robot's model through the grid and the validation scans chunk by chunk (batched over the
robots with vmap under --sim-batching vmap). `--device cuda` (with
--backend sim, and --sim-batching vmap) runs the whole team on a GPU.

Metrics per robot: ssim and mse of its predicted occupancy grid against the ground truth (the
paper's metric.py: the map at every `stride`-th pixel, skimage SSIM with the ground truth's data
range), and val_loss: the mean BCE on scans from random free-space poses. The paper logs 25 × that
mean (a sum over 25 batch means); divide its numbers by 25 to compare.
"""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, Dict, List, Optional

import networkx as nx
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .. import topology as topo
from ..errors import UsageError
from ..training.task import CENTRALIZED, Robot, Task
from ..team import StackedModel

if TYPE_CHECKING:
    from ..data.floorplan import DensityFunction, FloorPlan

CENTRALIZED_ROBOTS = 7          # paths generated for the centralized reference (the paper's team)
PAPER_LONG_SIDE = 2167          # pixels of the paper's plan's long side (experiment-spec §4.1)
PAPER_COMM_RADIUS = 1500 / math.hypot(2167, 1608)  # the paper's 1500 px over its map diagonal ≈ 0.556
MESH_COLUMNS = 271              # the paper's evaluation grid is 201 × 271 points (every 8th pixel)
EVAL_CHUNK = 20_000             # points per forward pass in evaluation (bounds activation memory)
SCAN_CACHE_VERSION = 1          # bump when the lidar's output for the same settings changes


def default_scan_cache() -> str:
    """~/.cache/cocol_dist/scans (or under $XDG_CACHE_HOME)."""
    root = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(root, "cocol_dist", "scans")


def _digest(*parts) -> str:
    h = hashlib.sha256()
    for part in parts:
        h.update(part if isinstance(part, bytes) else repr(part).encode())
    return h.hexdigest()[:32]


def lidar_settings(lidar) -> tuple:
    return (lidar.beams, lidar.samples_per_beam, float(lidar.beam_length), lidar.coarse_samples,
            lidar.fine_samples, lidar.threshold, lidar.sample_exponent)


def cached_scans(lidar, poses: np.ndarray, plan_key: str, cache_dir: Optional[str]) -> torch.Tensor:
    """(M, points, 3) float32 scans (x, y, label) from every pose, as `lidar.scan(poses)`.

    With `cache_dir`, the scans are read from `<cache_dir>/<key>.npz` when that file exists, the key
    being a hash of the plan (`plan_key`), the poses and the lidar's settings; otherwise they are
    computed and written there (atomically: concurrent ranks may share the directory). The file holds
    x, y as float32 and the labels as uint8, so a cached and a computed run see identical tensors."""
    poses = np.ascontiguousarray(poses, dtype=np.float64)
    path = None
    if cache_dir:
        key = _digest(SCAN_CACHE_VERSION, plan_key, poses.shape, poses.tobytes(), lidar_settings(lidar))
        path = os.path.join(cache_dir, f"{key}.npz")
        if os.path.exists(path):
            try:
                with np.load(path) as f:
                    xy, labels = f["xy"], f["labels"]
                if xy.shape[:2] == labels.shape == (len(poses), lidar.points_per_scan):
                    return torch.from_numpy(np.concatenate([xy, labels[..., None].astype(np.float32)], axis=-1))
            except (OSError, ValueError, KeyError, EOFError):
                pass  # unreadable or truncated: compute and rewrite it
    scans = lidar.scan(poses)
    xy, labels = scans[..., :2].astype(np.float32), scans[..., 2].astype(np.uint8)
    if path:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp.npz"
        np.savez(tmp, xy=xy, labels=labels)
        os.replace(tmp, path)
    return torch.from_numpy(np.concatenate([xy, labels[..., None].astype(np.float32)], axis=-1))


class Sine(nn.Module):
    """SIREN first layer sin(scale·(Wx + b)), with the reference code's init U(±√(6/out_features))."""

    def __init__(self, inputs: int, outputs: int, scale: float):
        super().__init__()
        self.linear = nn.Linear(inputs, outputs)
        self.scale = scale
        bound = math.sqrt(6 / outputs)
        nn.init.uniform_(self.linear.weight, -bound, bound)

    def forward(self, x):
        return torch.sin(self.scale * self.linear(x))


class FourierNet(nn.Module):
    """The paper's FourierNet([2, 256, 64, 64, 64, 1], scale 0.05): sine layer, ReLU, three ReLU
    layers, sigmoid (25,601 parameters).

    The reference feeds raw pixel coordinates of a 2167-pixel-wide plan, so the sine layer's
    frequencies are tuned to that range. `input_scale` maps another plan's pixel coordinates to the
    same range (1.0 for a plan of the paper's size), keeping the model's resolution per map the same."""

    def __init__(self, widths=(2, 256, 64, 64, 64, 1), scale: float = 0.05, input_scale: float = 1.0):
        super().__init__()
        layers: List[nn.Module] = [Sine(widths[0], widths[1], scale), nn.ReLU()]
        for a, b in zip(widths[1:-2], widths[2:-1]):
            layers += [nn.Linear(a, b), nn.ReLU()]
        layers += [nn.Linear(widths[-2], widths[-1]), nn.Sigmoid()]
        self.net = nn.Sequential(*layers)
        self.input_scale = input_scale

    def forward(self, xy):
        return self.net(xy * self.input_scale).squeeze(-1)


class Route:
    """Where one robot stands at each round: pose p(k) = (W − 1 + k·s) mod M of its M interpolated
    poses (W = the window, at most M; s = scans per round). The robot's data window (`ScanStream`) and
    the team's graph (`_Positions`) both read the pose from here, so they cannot drift apart."""

    def __init__(self, poses: np.ndarray, window: int, scans_per_round: int):
        self.poses = poses  # (M, 2) world positions along the closed loop
        self.window, self.scans_per_round = min(window, len(poses)), scans_per_round

    def index(self, round: int) -> int:
        return (self.window - 1 + round * self.scans_per_round) % len(self.poses)

    def position(self, round: int) -> np.ndarray:
        return self.poses[self.index(round)]


class ScanStream:
    """One robot's scans along its loop and the sliding window of the latest `window` of them.

    `move_to(k)` puts the robot at pose p(k) of its `Route`; `next()` draws `batch_size` labelled points
    uniformly from the window (seeded; the generator state is checkpointed, the position follows from k)."""

    def __init__(self, poses: np.ndarray, scans: torch.Tensor, window: int, scans_per_round: int,
                 batch_size: int, seed: int):
        self.route, self.scans = Route(poses, window, scans_per_round), scans  # scans: (M, points, 3) x, y, label
        self.poses, self.window, self.batch_size = poses, self.route.window, batch_size
        self.generator = torch.Generator().manual_seed(seed)
        self.index = self.route.index(0)

    def move_to(self, round: int) -> None:
        self.index = self.route.index(round)

    def position(self, round: Optional[int] = None) -> np.ndarray:
        return self.poses[self.index] if round is None else self.route.position(round)

    def next(self):
        points = self.scans.shape[1]
        draw = torch.randint(self.window * points, (self.batch_size,), generator=self.generator)
        draw = draw.to(self.scans.device)  # the generator stays on the CPU: the same draws on any device
        scan = (self.index - self.window + 1 + draw // points) % len(self.poses)  # the loop wraps around
        rows = self.scans[scan, draw % points]
        return rows[:, :2], rows[:, 2]

    def state(self) -> dict:
        return {"generator": self.generator.get_state()}

    def load_state(self, state: dict) -> None:
        self.generator.set_state(state["generator"])


@dataclass
class World:
    """Everything every rank derives identically from the plan, the trajectories and the seed."""
    occupancy: np.ndarray          # ground truth, 1 = occupied
    poses: List[np.ndarray]        # per robot, (M_i, 2) interpolated world positions
    lidar: object
    mesh_xy: torch.Tensor          # (rows·cols, 2) evaluation grid, row-major
    mesh_truth: np.ndarray         # (rows, cols) ground truth on the grid
    val_xy: torch.Tensor
    val_labels: torch.Tensor
    radius: float                  # communication radius in world units
    describe: dict
    plan_key: str = ""             # hash of the ground truth (the scan cache's key)
    scan_cache: Optional[str] = None
    plan: Optional["FloorPlan"] = None   # the plan and the robots' waypoints, written beside a run
    waypoints: Optional[List[np.ndarray]] = None

    def to(self, device) -> "World":
        self.mesh_xy, self.val_xy, self.val_labels = (t.to(device) for t in (self.mesh_xy, self.val_xy,
                                                                             self.val_labels))
        return self


def _stride(shape) -> int:
    return max(1, round(max(shape) / MESH_COLUMNS))


def predict_grid(model: nn.Module, world: World) -> np.ndarray:
    """A robot's occupancy prediction on the evaluation grid, shaped like `world.mesh_truth`."""
    prediction = _predict(lambda xy: model(xy).unsqueeze(0), world.mesh_xy)[0]
    return prediction.reshape(world.mesh_truth.shape).double().numpy()


def _predict(models, xy: torch.Tensor) -> torch.Tensor:
    """(robots, points) predictions of `models` (points -> (robots, points)) in EVAL_CHUNK pieces."""
    with torch.no_grad():
        return torch.cat([models(xy[i:i + EVAL_CHUNK]) for i in range(0, len(xy), EVAL_CHUNK)], dim=1).cpu()


def evaluate_models(models, world: World) -> List[dict]:
    """ssim, mse and val_loss of every robot's model at once: `models(xy)` maps (points, 2) to (robots, points)
    (a StackedModel with shared_input, batched over the robots with vmap when it vectorises)."""
    grids = _predict(models, world.mesh_xy).reshape(-1, *world.mesh_truth.shape).double().numpy()
    with torch.no_grad():
        bce = sum((F.binary_cross_entropy(
            models(world.val_xy[i:i + EVAL_CHUNK]),
            world.val_labels[i:i + EVAL_CHUNK].expand(len(grids), -1), reduction="none").sum(dim=1).double().cpu()
            for i in range(0, len(world.val_xy), EVAL_CHUNK)), torch.zeros(len(grids), dtype=torch.float64))
    return [{**map_metrics(grid, world.mesh_truth), "val_loss": float(b) / len(world.val_xy)}
            for grid, b in zip(grids, bce)]


def map_metrics(pred: np.ndarray, truth: np.ndarray) -> dict:
    """MSE and SSIM (scikit-image, data range of the ground truth) of a predicted grid, as metric.py."""
    from skimage.metrics import structural_similarity
    return {"mse": float(np.mean((pred - truth) ** 2)),
            "ssim": float(structural_similarity(truth, pred, data_range=float(truth.max() - truth.min())))}


class MappingTask(Task):
    """Neural implicit mapping: robots scan a floor plan with a 2D lidar along their paths and learn one
    occupancy field (paper §V-B). torchrun --nproc_per_node 7 examples/mapping.py --algorithm cocol;
    without --floorplan a plan is generated, without --trajectories paths are generated on it."""
    name = "mapping"
    metrics = ("ssim", "mse", "val_loss")
    default_rounds = 1000
    default_eval_every = 50
    default_topology = "disk"
    topologies = {"disk": "the disk graph of the robots' current positions (--comm-radius), every round"}
    sim_batching = "loop"

    def __init__(self):
        self._paths: Dict[tuple, Paths] = {}  # paths() of each configuration, shared by graph and data

    def add_arguments(self, g):
        g.add_argument("--floorplan", default=None,
                       help="occupancy PNG (0 = free, 255 = wall or outside); default: a generated plan")
        g.add_argument("--plan-seed", type=int, default=0, help="seed of the generated plan and trajectories")
        g.add_argument("--plan-size", type=int, nargs=2, default=(400, 540), metavar=("ROWS", "COLS"),
                       help="size of a generated plan in pixels (the paper's aspect ratio, a quarter of its side)")
        g.add_argument("--trajectories", default=None,
                       help="directory of 1.npy … N.npy closed-loop waypoints (K×2, coordinates in [−1, 1]); "
                            "default: generated for --scenario")
        g.add_argument("--scenario", default="low", choices=["low", "high"],
                       help="generated paths: low heterogeneity (paths overlap a lot) or high (own rooms)")
        g.add_argument("--scans-per-robot", type=int, default=2430,
                       help="generated paths: about this many poses (one scan each) per robot (the paper: 2430)")
        g.add_argument("--points-per-segment", type=int, default=30,
                       help="interpolated poses (one scan each) between two waypoints (the paper's spline_res)")
        g.add_argument("--window", type=int, default=400, help="a robot trains on its latest W scans")
        g.add_argument("--scans-per-round", type=int, default=10,
                       help="poses a robot advances along its path per round")
        g.add_argument("--batch-size", type=int, default=2000,
                       help="points per gradient (the paper: 12,500; smaller fits a 2-core machine)")
        g.add_argument("--comm-radius", type=float, default=round(PAPER_COMM_RADIUS, 3),
                       help="radio range as a fraction of the map diagonal (the paper: 1500 px of 2698)")
        g.add_argument("--val-scans", type=int, default=100,
                       help="validation scans from random free poses (the paper: 500)")
        g.add_argument("--border", type=int, default=None,
                       help="pixels marked occupied on every side of a --floorplan image, so that no beam leaves "
                            "it (default: the paper's 30 px of 2167, scaled to the image's larger side)")
        g.add_argument("--scan-cache", default=default_scan_cache(),
                       help="directory for the lidar scans of every path, computed once per plan, path and lidar "
                            "settings and reused by later runs ('none': compute them every run)")
        g.add_argument("--schedule-rounds", type=int, default=None,
                       help="length of the lr decay, when longer than --rounds: the run is then the first --rounds "
                            "rounds of a --schedule-rounds run (its lr_final is set to the schedule's value at the "
                            "last round run), e.g. a fraction of the paper's 4000 rounds")
        g.add_argument("--device", default="cpu",
                       help="torch device of the models and scans, e.g. cuda (with --backend sim or centralized; "
                            "gloo robots exchange CPU tensors)")

    def configure(self, args):
        """--schedule-rounds K > --rounds R: make the log decay over R rounds the first R rounds of the decay
        over K (lr_k = lr·(lr_final/lr)^(k/(K−1)) for k < R), by ending it at that decay's round R − 1."""
        if args.schedule_rounds is None:
            return
        if args.schedule_rounds < args.rounds:
            raise UsageError(f"--schedule-rounds {args.schedule_rounds} is shorter than --rounds {args.rounds}")
        if args.algorithm != CENTRALIZED and args.algorithm not in self._algorithms():
            return
        defaults = self.algorithm_defaults(args.algorithm)
        lr = args.lr if args.lr is not None else defaults.get("lr")
        lr_final = args.lr_final if args.lr_final is not None else defaults.get("lr_final")
        if lr is None or lr_final is None or args.rounds <= 1:
            return  # no decay to cut
        args.lr_final = lr * (lr_final / lr) ** ((args.rounds - 1) / (args.schedule_rounds - 1))

    @staticmethod
    def _algorithms():
        from ..algorithms import ALGORITHMS
        return ALGORITHMS

    def algorithm_defaults(self, algorithm):
        # experiment-spec §4.9. CoCoL: the paper's text says Adam, T = 5, μ = 1e-3; its code runs SGD,
        # T = 1, μ = 1e-4. Both were measured (docs/results/mapping.md); the default is the better one.
        decay = {"lr": 1e-3, "lr_final": 1e-4}
        return {
            "cocol": {**decay, "local_steps": 5, "mu": 1e-3, "inner": "adam"},
            "dinno": {**decay, "local_steps": 5, "rho": 0.3, "rho_scaling": 1.0004, "inner": "adam"},
            "dsgt": {"lr": 1e-3},
            "kgt": {"lr": 5e-3, "local_steps": 5, "outer_lr": 1.0},
            "dsgd": {"lr": 1e-3, "inner": "sgd"},
            "allreduce": {**decay, "inner": "adam"},
            # as many steps per round as CoCoL/DiNNO take locally, each on every robot's batch pooled
            CENTRALIZED: {**decay, "local_steps": 5, "inner": "adam"},
        }[algorithm]

    # -- the world ----------------------------------------------------------------------------------
    def paths(self, cfg: dict, robots: int) -> "Paths":
        """The plan and every robot's interpolated path (identical on every rank), computed once per
        configuration: the graph (`topology`) and the data (`world`) are built from the same poses."""
        from ..data import floorplan as fp, trajectories as tr
        key = tuple(repr(cfg.get(k)) for k in _PATH_FLAGS) + (robots,)
        if key in self._paths:
            return self._paths[key]
        try:
            if cfg["floorplan"]:
                plan = fp.FloorPlan(fp.load_floorplan(cfg["floorplan"]))
                border = cfg.get("border")
                border = fp.default_border(plan.shape) if border is None else border
                plan = fp.FloorPlan(fp.add_border(plan.occupancy, border, name=f"floor plan {cfg['floorplan']}"))
                source = os.path.abspath(cfg["floorplan"])
            else:
                plan = fp.generate_floorplan(seed=cfg["plan_seed"], size=tuple(cfg["plan_size"]))
                source = f"generated plan (seed {cfg['plan_seed']}, {cfg['plan_size'][0]}×{cfg['plan_size'][1]})"
            if cfg["trajectories"]:
                waypoints = tr.load_waypoints(cfg["trajectories"], robots=robots)
                paths = os.path.abspath(cfg["trajectories"])
            else:
                waypoints = tr.generate_trajectories(plan, robots=robots, scenario=cfg["scenario"],
                                                     seed=cfg["plan_seed"], scans_per_robot=cfg["scans_per_robot"],
                                                     points_per_segment=cfg["points_per_segment"])
                paths = f"generated ({cfg['scenario']} heterogeneity, seed {cfg['plan_seed']})"
        except (ValueError, OSError) as exc:
            raise UsageError(str(exc)) from None
        occupancy = plan.occupancy
        density = fp.density_function(occupancy)
        poses = []
        for i, w in enumerate(waypoints):
            path = tr.interpolate(fp.normalized_to_world(w, occupancy.shape), cfg["points_per_segment"])
            blocked = density(path[:, 0], path[:, 1]) >= 0.5
            if blocked.any():
                k = int(np.argmax(blocked))
                raise UsageError(f"robot {i}'s path enters a wall at pose {k} "
                                 f"({path[k, 0]:.1f}, {path[k, 1]:.1f}); fix its waypoints ({i + 1}.npy)")
            poses.append(path)
        radius = cfg["comm_radius"] * math.hypot(*occupancy.shape)
        positions = _Positions(poses, cfg["window"], cfg["scans_per_round"])
        self._paths[key] = Paths(plan, waypoints, density, poses, _DiskSchedule(positions, radius),
                                 f"{source}; paths: {paths}")
        return self._paths[key]

    def topology(self, cfg, n):
        """--topology disk: round k's graph is the disk graph of the robots' positions at round k."""
        return self.paths(cfg, n).disk

    def world(self, cfg: dict, robots: int) -> World:
        """Plan, paths, scans' simulator, evaluation grid and validation scans (identical on every rank)."""
        from ..data import floorplan as fp, lidar as ld
        layout = self.paths(cfg, robots)
        occupancy, poses = layout.plan.occupancy, layout.poses
        lidar = ld.Lidar2D(layout.density)
        xs, ys = fp.grid_axes(occupancy.shape)
        stride = _stride(occupancy.shape)
        gx, gy = np.meshgrid(xs[::stride], ys[::stride])
        mesh_xy = torch.tensor(np.stack([gx.ravel(), gy.ravel()], 1), dtype=torch.float32)
        rng = np.random.default_rng(cfg["seed"] + 7919)  # the same validation scans on every rank
        plan_key = _digest(occupancy.shape, np.packbits(occupancy >= 0.5).tobytes())
        scan_cache = None if str(cfg.get("scan_cache", "none")).lower() in ("", "none") else cfg["scan_cache"]
        val = cached_scans(lidar, ld.random_free_poses(occupancy, cfg["val_scans"], rng), plan_key,
                           scan_cache).reshape(-1, 3)
        describe = {"source": layout.source, "plan_shape": list(occupancy.shape),
                    "free_fraction": float((occupancy < 0.5).mean()), "poses_per_robot": [len(p) for p in poses],
                    "window": cfg["window"], "scans_per_round": cfg["scans_per_round"],
                    "batch_size": cfg["batch_size"], "validation_points": int(len(val)),
                    "grid": list(gx.shape), "grid_stride": stride,
                    "comm_radius_px": layout.disk.radius}
        return World(occupancy=occupancy, poses=poses, lidar=lidar, mesh_xy=mesh_xy,
                     mesh_truth=occupancy[::stride, ::stride].astype(np.float64),
                     val_xy=val[:, :2].contiguous(), val_labels=val[:, 2].contiguous(),
                     radius=layout.disk.radius, describe=describe, plan_key=plan_key,
                     scan_cache=scan_cache, plan=layout.plan, waypoints=layout.waypoints)

    def _streams(self, cfg, world, robots: List[int], device="cpu") -> List[ScanStream]:
        out = []
        for i in robots:
            scans = cached_scans(world.lidar, world.poses[i], world.plan_key, world.scan_cache).to(device)
            out.append(ScanStream(world.poses[i], scans, cfg["window"], cfg["scans_per_round"],
                                  cfg["batch_size"], seed=cfg["seed"] * 1000 + i + 1))
        return out

    @staticmethod
    def _device(cfg) -> torch.device:
        device = torch.device(cfg.get("device") or "cpu")
        if device.type != "cpu":
            if cfg.get("backend", "gloo") == "gloo" and cfg["algorithm"] != CENTRALIZED:
                raise UsageError(f"--device {device} needs --backend sim (or --algorithm centralized): "
                                 "gloo robots exchange CPU tensors")
            if device.type == "cuda" and not torch.cuda.is_available():
                raise UsageError(f"--device {device}: torch finds no CUDA device on this machine")
        return device

    def _model(self, world):
        return FourierNet(input_scale=PAPER_LONG_SIDE / max(world.occupancy.shape))

    def _evaluate(self, model, world):
        return evaluate_models(lambda xy: model(xy).unsqueeze(0), world)[0]

    def _common(self, cfg, n, movers):
        """The per-round hook and the graph's log fields, shared by robot() and team()."""
        state = {"round": 0}

        def begin_round(k):
            state["round"] = k
            for s in movers:
                s.move_to(k)

        if cfg["topology"] != "disk":
            return begin_round, None  # the graph facts below describe the disk graph only

        disk = self.topology(cfg, n)

        def log_fields():
            k = state["round"]
            graph = disk(k)
            return {"graph_edges": graph.number_of_edges(), "graph_connected": bool(nx.is_connected(graph)),
                    "disconnected_rounds": disk.disconnected_before(k + 1)}
        return begin_round, log_fields

    @staticmethod
    def _writer(world: World):
        """Saves the plan (PNG) and the waypoints (1.npy … N.npy) beside the run, so any run can be
        replayed and its maps drawn later (rank 0, once)."""
        from ..data import floorplan as fp, trajectories as tr

        def write(out_dir: str) -> None:
            assert world.plan is not None and world.waypoints is not None  # world() sets both
            fp.save_floorplan(world.plan.occupancy, os.path.join(out_dir, "floorplan.png"))
            tr.save_waypoints(world.waypoints, os.path.join(out_dir, "trajectories"))
        return write

    def robot(self, cfg, rank, n):
        centralized = cfg["algorithm"] == CENTRALIZED
        # centralized: one process learns from every robot's scans (all files in --trajectories)
        world = self.world(cfg, None if centralized and cfg["trajectories"] else CENTRALIZED_ROBOTS
                           if centralized else n)
        device = self._device(cfg)
        world.to(device)
        streams = self._streams(cfg, world, range(len(world.poses)) if centralized else [rank], device)
        model = self._model(world).to(device)
        begin_round, log_fields = self._common(cfg, n, streams)

        def next_loss():
            # centralized: one batch from every robot's window per step, pooled (the paper's notebook)
            xs, ys = zip(*(s.next() for s in streams))
            return F.binary_cross_entropy(model(torch.cat(xs)), torch.cat(ys))

        return Robot(model=model, next_loss=next_loss, evaluate=lambda: self._evaluate(model, world),
                     describe=world.describe, begin_round=begin_round, write_files=self._writer(world),
                     log_fields=None if centralized else log_fields,
                     state=lambda: [s.state() for s in streams],
                     load_state=lambda states: [s.load_state(x) for s, x in zip(streams, states)])

    def team(self, cfg, n, vectorize=False):
        device = self._device(cfg)
        world = self.world(cfg, n).to(device)
        streams = self._streams(cfg, world, range(n), device)
        template = self._model(world).to(device)
        model = StackedModel(template, n, vectorize=vectorize)
        begin_round, log_fields = self._common(cfg, n, streams)

        def next_loss():
            xs, ys = zip(*(s.next() for s in streams))
            out = model(torch.stack(xs))  # (robots, batch)
            # the sum of the robots' own mean BCEs, in one call
            return F.binary_cross_entropy(out, torch.stack(ys), reduction="none").mean(dim=1).sum()

        def evaluate():
            return evaluate_models(lambda xy: model(xy, shared_input=True), world)

        return Robot(model=model, next_loss=next_loss, evaluate=evaluate, describe=world.describe,
                     save=lambda i: {k: v.cpu() for k, v in model.robot_state_dict(i).items()},
                     begin_round=begin_round, log_fields=log_fields,
                     write_files=self._writer(world),
                     state=lambda: [s.state() for s in streams],
                     load_state=lambda states: [s.load_state(x) for s, x in zip(streams, states)])


class _Positions:
    """Every robot's position at any round, from its `Route` alone (no communication)."""

    def __init__(self, poses, window: int, scans_per_round: int):
        self.routes = [Route(p, window, scans_per_round) for p in poses]

    def __call__(self, round: int) -> np.ndarray:
        return np.stack([r.position(round) for r in self.routes])


@dataclass
class Paths:
    """The plan, every robot's waypoints and interpolated path, and the disk graph they give each round."""
    plan: "FloorPlan"
    waypoints: List[np.ndarray]
    density: "DensityFunction"
    poses: List[np.ndarray]
    disk: "_DiskSchedule"
    source: str


_PATH_FLAGS = ("floorplan", "border", "plan_seed", "plan_size", "trajectories", "scenario", "scans_per_robot",
               "points_per_segment", "window", "scans_per_round", "comm_radius")


class _DiskSchedule(topo.TimeVarying):
    """Round k's graph: the disk graph of the robots' positions at round k."""

    def __init__(self, positions: _Positions, radius: float):
        super().__init__(lambda k: topo.disk(positions(k), radius))
        self.positions, self.radius = positions, radius
        self._cache: dict = {}
        self._disconnected = [0]  # _disconnected[k] = disconnected graphs among rounds 0..k-1

    def __call__(self, round: int):
        graph = self._cache.get(round)
        if graph is None:
            graph = super().__call__(round)
            if len(self._cache) > 8:
                self._cache.clear()
            self._cache[round] = graph
        return graph

    def disconnected_before(self, round: int) -> int:
        while len(self._disconnected) <= round:
            k = len(self._disconnected) - 1
            self._disconnected.append(self._disconnected[-1] + (not nx.is_connected(self(k))))
        return self._disconnected[round]

    def __repr__(self) -> str:
        return f"disk graph of the robots' positions each round (radius {self.radius:.1f} px)"


# -- pictures (the paper's Figs. 4-5) -------------------------------------------------------------

def load_run_world(run_dir: str):
    """(config, World, task) of a run directory, rebuilt from the plan and waypoints it saved (or of a
    directory `cocol-dist floorplan` wrote: floorplan.png and trajectories/, default settings)."""
    import json
    from ..training.flags import build_parser
    config = os.path.join(run_dir, "config.json")
    if os.path.exists(config):
        with open(config) as f:
            cfg = json.load(f)
    else:
        cfg = vars(build_parser(MappingTask()).parse_args([]))
    cfg = {**cfg, "floorplan": os.path.join(run_dir, "floorplan.png"),
           "trajectories": os.path.join(run_dir, "trajectories"), "val_scans": 1}
    task = MappingTask()
    robots = len([f for f in os.listdir(cfg["trajectories"]) if f.endswith(".npy")])
    return cfg, task.world(cfg, robots), task


def robot_map(run_dir: str, robot: int = 0) -> np.ndarray:
    """Robot `robot`'s final predicted occupancy grid of a run (models/robot<i>.pt)."""
    cfg, world, task = load_run_world(run_dir)
    model = task._model(world)
    path = os.path.join(run_dir, "models", f"robot{robot}.pt")
    if not os.path.exists(path):
        raise FileNotFoundError(f"{path} is missing: did the run finish (robots: {cfg.get('robots')})?")
    model.load_state_dict(torch.load(path, weights_only=True, map_location="cpu"))
    return predict_grid(model, world)


def _extent(shape):
    from ..data import floorplan as fp
    xs, ys = fp.grid_axes(shape)
    return (xs[0], xs[-1], ys[-1], ys[0])  # image row 0 at the top, as the PNG


def draw_world(run_dir: str, out_png: str) -> str:
    """The ground-truth plan with every robot's path (and its start) drawn on it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from ..data import floorplan as fp, trajectories as tr
    _, world, _ = load_run_world(run_dir)
    shape = world.occupancy.shape
    seen = tr.coverage([fp.world_to_normalized(p, shape) for p in world.poses], world.occupancy)
    sight = tr.COVERAGE_RANGE_FRACTION * max(shape)
    fig = Figure(figsize=(7, 7 * shape[0] / shape[1] + 0.8))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot(1, 1, 1)
    ax.imshow(world.occupancy, cmap="gray_r", extent=_extent(shape), vmin=0, vmax=1)
    for i, path in enumerate(world.poses):
        ax.plot(path[:, 0], path[:, 1], linewidth=1.4, color=f"C{i % 10}",
                label=f"robot {i}: sees {seen['robot'][i]:.0%}, {seen['exclusive'][i]:.0%} of it alone")
        ax.plot(*path[0], marker="o", color=f"C{i % 10}")
    ax.set_title(f"ground truth and the robots' paths (dot: start)\nthe team sees {seen['team']:.0%} of the free "
                 f"space (line of sight within {sight:.0f} px)", fontsize="medium")
    ax.legend(loc="upper left", bbox_to_anchor=(0.0, -0.01), fontsize="x-small", ncol=2, frameon=False)
    ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110, bbox_inches="tight")
    return out_png


def draw_maps(run_dirs: List[str], out_png: str, robot: int = 0, labels: Optional[List[str]] = None) -> str:
    """Ground truth beside robot `robot`'s reconstruction in each run (the paper's Fig. 5), with SSIM."""
    import json
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    _, world, _ = load_run_world(run_dirs[0])
    panels = [("ground truth", world.mesh_truth)]
    for k, run in enumerate(run_dirs):
        with open(os.path.join(run, "config.json")) as f:
            label = labels[k] if labels else json.load(f).get("label") or os.path.basename(run)
        central = not os.path.exists(os.path.join(run, "models", f"robot{robot}.pt"))
        grid = robot_map(run, 0 if central else robot)
        panels.append((f"{label}\nSSIM {map_metrics(grid, world.mesh_truth)['ssim']:.3f}", grid))
    rows, cols = world.mesh_truth.shape
    fig = Figure(figsize=(2.6 * len(panels), 2.6 * rows / cols + 0.7))
    FigureCanvasAgg(fig)
    for k, (title, grid) in enumerate(panels):
        ax = fig.add_subplot(1, len(panels), k + 1)
        ax.imshow(grid, cmap="gray_r", vmin=0, vmax=1, interpolation="nearest")
        ax.set_title(title, fontsize="small")
        ax.set_axis_off()
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    return out_png
