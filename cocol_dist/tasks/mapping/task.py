"""`MappingTask`: the mapping example's flags, paper defaults, and its robot (gloo) and team (simulated)."""
from __future__ import annotations

import math
import os
from typing import Dict, List

import networkx as nx
import numpy as np
import torch
import torch.nn.functional as F

from ...errors import UsageError
from ...team import StackedModel
from ...training.task import CENTRALIZED, Robot, Task
from .model import FourierNet, evaluate_models
from .world import (PAPER_COMM_RADIUS, PAPER_LONG_SIDE, PATH_FLAGS, DiskSchedule, Paths, Positions, ScanStream, World,
                    _digest, _stride, cached_scans, default_scan_cache)

CENTRALIZED_ROBOTS = 7          # paths generated for the centralized reference (the paper's team)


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
        from ...algorithms import ALGORITHMS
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
        from ...data import floorplan as fp, trajectories as tr
        key = tuple(repr(cfg.get(k)) for k in PATH_FLAGS) + (robots,)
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
        positions = Positions(poses, cfg["window"], cfg["scans_per_round"])
        self._paths[key] = Paths(plan, waypoints, density, poses, DiskSchedule(positions, radius),
                                 f"{source}; paths: {paths}")
        return self._paths[key]

    def topology(self, cfg, n):
        """--topology disk: round k's graph is the disk graph of the robots' positions at round k."""
        return self.paths(cfg, n).disk

    def world(self, cfg: dict, robots: int) -> World:
        """Plan, paths, scans' simulator, evaluation grid and validation scans (identical on every rank)."""
        from ...data import floorplan as fp, lidar as ld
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
        from ...data import floorplan as fp, trajectories as tr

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
