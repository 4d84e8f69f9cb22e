"""The paper's world frame for floor plans (spec §4.2): pixels centred on the image, x along the columns
and y along the rows, and the waypoint files' normalised coordinates in [-1, 1]."""

from __future__ import annotations

from typing import Sequence, Tuple

import numpy as np


def grid_axes(shape: Sequence[int]) -> Tuple[np.ndarray, np.ndarray]:
    """(xs, ys): world coordinate of every column and of every row.

    xs = nx * linspace(-0.5, 0.5, nx) and ys = ny * linspace(-0.5, 0.5, ny), as in the paper, so the
    image spans [-nx/2, nx/2] x [-ny/2, ny/2] with a spacing of n/(n-1), slightly above one pixel.
    """
    ny, nx = int(shape[0]), int(shape[1])
    return nx * np.linspace(-0.5, 0.5, nx), ny * np.linspace(-0.5, 0.5, ny)


def pixel_to_world(pixels, shape: Sequence[int]) -> np.ndarray:
    """(..., 2) pixel (row, col), possibly fractional, to (..., 2) world (x, y)."""
    ny, nx = int(shape[0]), int(shape[1])
    rc = np.asarray(pixels, dtype=np.float64)
    x = nx * (rc[..., 1] / (nx - 1) - 0.5)
    y = ny * (rc[..., 0] / (ny - 1) - 0.5)
    return np.stack([x, y], axis=-1)


def world_to_pixel(points, shape: Sequence[int]) -> np.ndarray:
    """(..., 2) world (x, y) to (..., 2) fractional pixel (row, col); inverse of pixel_to_world."""
    ny, nx = int(shape[0]), int(shape[1])
    xy = np.asarray(points, dtype=np.float64)
    col = (xy[..., 0] / nx + 0.5) * (nx - 1)
    row = (xy[..., 1] / ny + 0.5) * (ny - 1)
    return np.stack([row, col], axis=-1)


def normalized_to_world(points, shape: Sequence[int]) -> np.ndarray:
    """Waypoint coordinates in [-1, 1] (x_norm, y_norm) to world (x, y): times (nx/2, ny/2)."""
    ny, nx = int(shape[0]), int(shape[1])
    return np.asarray(points, dtype=np.float64) * np.array([nx / 2.0, ny / 2.0])


def world_to_normalized(points, shape: Sequence[int]) -> np.ndarray:
    """World (x, y) to waypoint coordinates (x_norm, y_norm): divided by (nx/2, ny/2)."""
    ny, nx = int(shape[0]), int(shape[1])
    return np.asarray(points, dtype=np.float64) / np.array([nx / 2.0, ny / 2.0])
