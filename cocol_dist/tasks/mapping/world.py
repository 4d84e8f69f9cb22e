"""The mapping task's world, identical on every rank: the building's plan, each robot's route along its
closed loop and the lidar scans along it (cached on disk), the evaluation grid and validation scans,
and the disk graph the robots' positions give each round. A robot's pose at round k comes from one
place, `Route.index`, read by its data window (`ScanStream`) and by the graph (`Positions`) alike."""
from __future__ import annotations

import hashlib
import math
import os
from dataclasses import dataclass
from typing import TYPE_CHECKING, List, Optional

import networkx as nx
import numpy as np
import torch

from ... import topology as topo

if TYPE_CHECKING:
    from ...data.floorplan import DensityFunction, FloorPlan

PAPER_LONG_SIDE = 2167          # pixels of the paper's plan's long side (experiment-spec §4.1)
PAPER_COMM_RADIUS = 1500 / math.hypot(2167, 1608)  # the paper's 1500 px over its map diagonal ≈ 0.556
MESH_COLUMNS = 271              # the paper's evaluation grid is 201 × 271 points (every 8th pixel)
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


class Route:
    """Where one robot stands at each round: pose p(k) = (W − 1 + k·s) mod M of its M interpolated
    poses (W = the window, at most M; s = scans per round). The robot's data window (`ScanStream`) and
    the team's graph (`Positions`) both read the pose from here, so they cannot drift apart."""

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


class Positions:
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
    disk: "DiskSchedule"
    source: str


PATH_FLAGS = ("floorplan", "border", "plan_seed", "plan_size", "trajectories", "scenario", "scans_per_robot",
               "points_per_segment", "window", "scans_per_round", "comm_radius")


class DiskSchedule(topo.TimeVarying):
    """Round k's graph: the disk graph of the robots' positions at round k."""

    def __init__(self, positions: Positions, radius: float):
        # the library's one round -> graph cache: each round's disk graph is computed once
        super().__init__(topo.RoundCache(lambda k: topo.disk(positions(k), radius), size=8))
        self.positions, self.radius = positions, radius
        self._disconnected = [0]  # _disconnected[k] = disconnected graphs among rounds 0..k-1

    def disconnected_before(self, round: int) -> int:
        while len(self._disconnected) <= round:
            k = len(self._disconnected) - 1
            self._disconnected.append(self._disconnected[-1] + (not nx.is_connected(self(k))))
        return self._disconnected[round]

    def __repr__(self) -> str:
        return f"disk graph of the robots' positions each round (radius {self.radius:.1f} px)"
