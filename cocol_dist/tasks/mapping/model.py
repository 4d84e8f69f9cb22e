"""The mapping task's model (the paper's FourierNet) and its metrics: the predicted occupancy grid
against the ground truth (SSIM, MSE) and the BCE on validation scans."""
from __future__ import annotations

import math
from typing import List

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from .world import World

EVAL_CHUNK = 20_000             # points per forward pass in evaluation (bounds activation memory)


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
