"""Pictures of a mapping run (the paper's Figs. 4-5): the plan with the robots' paths, and the
robots' reconstructed maps beside the ground truth."""
from __future__ import annotations

import os
from typing import List, Optional

import numpy as np
import torch

from .model import map_metrics, predict_grid
from .task import MappingTask


def load_run_world(run_dir: str):
    """(config, World, task) of a run directory, rebuilt from the plan and waypoints it saved (or of a
    directory `cocol-dist floorplan` wrote: floorplan.png and trajectories/, default settings)."""
    import json
    from ...training.flags import build_parser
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
    from ...data import floorplan as fp
    xs, ys = fp.grid_axes(shape)
    return (xs[0], xs[-1], ys[-1], ys[0])  # image row 0 at the top, as the PNG


def draw_world(run_dir: str, out_png: str) -> str:
    """The ground-truth plan with every robot's path (and its start) drawn on it."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from ...data import floorplan as fp, trajectories as tr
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
