"""Waypoint files and the path through them (experiment spec §4.3): ``1.npy ... N.npy`` in one directory,
one robot each, a (K, 2) float array of closed-loop waypoints in normalised coordinates in [-1, 1]
(:func:`load_waypoints`, :func:`save_waypoints`), and :func:`interpolate`, the paper's cubic
``interp1d`` over the waypoint index (one lidar scan is taken at each interpolated pose)."""

from __future__ import annotations

import os
import re
from pathlib import Path
from typing import List, Optional, Sequence, Union

import numpy as np
from scipy.interpolate import interp1d

PathLike = Union[str, "os.PathLike[str]"]

#: Poses per waypoint interval (the paper's spline_res).
SPLINE_RES = 30
#: interp1d(kind="cubic") needs at least four points.
MIN_WAYPOINTS = 4

_NUMBERED = re.compile(r"^([1-9][0-9]*)\.npy$")

# ----------------------------------------------------------------------------------------------
# Waypoint files


def validate_waypoints(waypoints, name: str = "waypoints") -> np.ndarray:
    """(K, 2) float64 copy; ValueError naming ``name`` unless K >= 4, finite and within [-1, 1]."""
    arr = np.asarray(waypoints)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise ValueError(f"{name}: waypoints must have shape (K, 2), got {arr.shape}")
    if arr.shape[0] < MIN_WAYPOINTS:
        raise ValueError(f"{name}: {arr.shape[0]} waypoints, need at least {MIN_WAYPOINTS} for a cubic spline")
    if not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"{name}: waypoints must be numeric, got dtype {arr.dtype}")
    arr = arr.astype(np.float64)
    if not np.isfinite(arr).all():
        raise ValueError(f"{name}: waypoints contain NaN or infinity")
    if np.abs(arr).max() > 1.0:
        raise ValueError(
            f"{name}: waypoints must be normalised coordinates in [-1, 1], found |value| up to "
            f"{np.abs(arr).max():.4g}"
        )
    return arr


def load_waypoints(directory: PathLike, robots: Optional[int] = None) -> List[np.ndarray]:
    """Read ``1.npy ... N.npy`` (N = ``robots``, or every consecutively numbered file) from directory."""
    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"waypoint directory {directory}: no such directory")
    if robots is None:
        numbers = sorted(int(m.group(1)) for f in os.listdir(directory) if (m := _NUMBERED.match(f)))
        if not numbers:
            raise FileNotFoundError(f"waypoint directory {directory}: no 1.npy, 2.npy, ... files")
        robots = len(numbers)
        if numbers != list(range(1, robots + 1)):
            missing = sorted(set(range(1, numbers[-1] + 1)) - set(numbers))
            raise FileNotFoundError(
                f"waypoint directory {directory}: files are not numbered 1..N, missing "
                + ", ".join(f"{k}.npy" for k in missing[:5])
            )
    if robots < 1:
        raise ValueError(f"load_waypoints: robots must be >= 1, got {robots}")
    out = []
    for k in range(1, robots + 1):
        path = directory / f"{k}.npy"
        if not path.is_file():
            raise FileNotFoundError(f"waypoint file {path}: no such file ({robots} robots requested)")
        try:
            arr = np.load(path, allow_pickle=False)
        except ValueError as exc:
            raise ValueError(f"waypoint file {path}: not a numeric .npy array ({exc})") from exc
        out.append(validate_waypoints(arr, name=f"waypoint file {path}"))
    return out


def save_waypoints(waypoints: Sequence[np.ndarray], directory: PathLike) -> List[Path]:
    """Write robot k's waypoints to ``directory/{k}.npy`` (k from 1); returns the paths.

    Refuses (FileExistsError) when the directory already holds higher-numbered files, which
    ``load_waypoints(directory)`` would otherwise read as extra robots.
    """
    directory = Path(directory)
    arrays = [validate_waypoints(w, name=f"robot {k + 1}") for k, w in enumerate(waypoints)]
    directory.mkdir(parents=True, exist_ok=True)
    stale = sorted(
        f for f in os.listdir(directory) if (m := _NUMBERED.match(f)) and int(m.group(1)) > len(arrays)
    )
    if stale:
        raise FileExistsError(
            f"waypoint directory {directory}: already holds {', '.join(stale[:5])} beyond the "
            f"{len(arrays)} robots being saved; remove them or use another directory"
        )
    paths = []
    for k, arr in enumerate(arrays, start=1):
        path = directory / f"{k}.npy"
        np.save(path, arr)
        paths.append(path)
    return paths


# ----------------------------------------------------------------------------------------------
# Interpolation


def interpolate(waypoints, points_per_segment: int = SPLINE_RES) -> np.ndarray:
    """The paper's path: cubic interp1d of x and y over the waypoint index.

    A loop whose last waypoint differs from its first is closed by appending the first. With K
    waypoints (after closing) it returns points_per_segment * (K - 1) poses at equally spaced
    index values from 0 to K - 1 (paper: 82 waypoints -> 2430 poses). Interpolation is linear in
    the coordinates, so normalised and world coordinates give the same path up to scale.
    """
    pts = np.asarray(waypoints, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"interpolate: waypoints must have shape (K, 2), got {pts.shape}")
    if not np.array_equal(pts[0], pts[-1]):
        pts = np.vstack([pts, pts[:1]])
    if len(pts) < MIN_WAYPOINTS:
        raise ValueError(f"interpolate: {len(pts)} waypoints (closed), need at least {MIN_WAYPOINTS}")
    index = np.arange(len(pts))
    u = np.linspace(0.0, index[-1], points_per_segment * index[-1])
    return interp1d(index, pts, kind="cubic", axis=0)(u)
