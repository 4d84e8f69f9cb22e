"""Floor plans for the neural implicit mapping experiment (experiment spec §4.1-§4.2).

An occupancy grid is a float array of shape (rows, cols) with 0 = free and 1 = wall or outside the
building. On disk it is the paper's format: an 8-bit grayscale PNG with 0 = free and 255 = wall.

* :func:`load_floorplan` / :func:`save_floorplan` read and write that PNG (exact round trip).
* :func:`generate_floorplan` builds a procedural plan (outer walls, corridors, rooms, doors, one
  connected free space) because the paper's CubiCasa plan is not available offline. It returns a
  :class:`FloorPlan`, which also lists the room rectangles that trajectory generation visits (its
  cells and doors: :mod:`cocol_dist.data.building_cells`).
* :func:`grid_axes`, :func:`pixel_to_world`, :func:`world_to_pixel`, :func:`normalized_to_world`,
  :func:`world_to_normalized`: the paper's world frame, in pixels centred on the image, x along the
  columns and y along the rows (defined in :mod:`cocol_dist.data.frames`, re-exported here).
* :func:`density_function`: the paper's density, a cubic interpolating spline of the occupancy grid.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import List, Optional, Sequence, Tuple, Union

import networkx as nx
import numpy as np
from PIL import Image, UnidentifiedImageError
from scipy import ndimage
from scipy.interpolate import RectBivariateSpline

from .building_cells import Rect, _Cell, _opening, _shared_walls, _split_rect
from .frames import grid_axes, normalized_to_world, pixel_to_world, world_to_normalized, world_to_pixel

__all__ = [
    "FREE",
    "OCCUPIED",
    "PNG_WALL",
    "PNG_THRESHOLD",
    "FloorPlanError",
    "FloorPlan",
    "Rect",
    "load_floorplan",
    "save_floorplan",
    "add_border",
    "default_border",
    "generate_floorplan",
    "grid_axes",
    "pixel_to_world",
    "world_to_pixel",
    "normalized_to_world",
    "world_to_normalized",
    "DensityFunction",
    "density_function",
]

PathLike = Union[str, "os.PathLike[str]"]

FREE = 0.0
OCCUPIED = 1.0
#: PNG value of a wall pixel (free pixels are 0).
PNG_WALL = 255
#: Gray values >= this are walls when a PNG is not strictly binary.
PNG_THRESHOLD = 128
#: Spline degree of the density (the paper's RectBivariateSpline default, kx = ky = 3).
SPLINE_DEGREE = 3

# generate_floorplan internals.
#: Minimum wall left on each side of a door, so a door never opens into a wall junction.
DOOR_JAMB = 4
#: The main corridor and the cross corridors are placed within this central band of the building.
CORRIDOR_BAND = (0.3, 0.7)
#: Probability that the cross corridor above/below the main corridor exists (at least one always does).
CROSS_CORRIDOR_PROBABILITY = 0.75
#: Spanning-tree edge weights: corridor-corridor junctions first, then room-corridor doors, then
#: room-room doors; a random jitter in [0, 1) varies the tree per seed.
EDGE_WEIGHT = {"corridor-corridor": 0.0, "room-corridor": 1.0, "room-room": 2.0}
#: Extra spanning-tree weight of a door whose wall is too short for full DOOR_JAMB jambs.
NARROW_DOOR_PENALTY = 10.0


class FloorPlanError(ValueError):
    """An unusable floor-plan file or array (the message names the file and the problem)."""


@dataclass
class FloorPlan:
    """An occupancy grid (0 = free, 1 = occupied) with what is known about its layout.

    ``rooms``, ``corridors`` and ``doors`` are lists of :data:`Rect` free rectangles. A generated plan
    fills them; a plan loaded from a PNG has empty lists (trajectory generation then derives regions
    from the free space itself).
    """

    occupancy: np.ndarray
    rooms: List[Rect] = field(default_factory=list)
    corridors: List[Rect] = field(default_factory=list)
    doors: List[Rect] = field(default_factory=list)

    @property
    def shape(self) -> Tuple[int, int]:
        return tuple(self.occupancy.shape)

    @property
    def free_fraction(self) -> float:
        """Fraction of pixels that are free (the paper's plan: 0.674 with its border)."""
        return float(np.mean(self.occupancy < 0.5))

    def density(self) -> "DensityFunction":
        return density_function(self.occupancy)


# ----------------------------------------------------------------------------------------------
# PNG I/O


def load_floorplan(
    path: PathLike,
    border_width: Optional[int] = None,
    *,
    strict: bool = False,
) -> np.ndarray:
    """Read the paper's floor-plan PNG into a float occupancy grid in {0, 1} (0 = free, 1 = wall).

    The paper's file is 8-bit grayscale with only the values 0 and 255. Other gray values (from
    anti-aliasing or resampling) are thresholded: values >= :data:`PNG_THRESHOLD` (128) are walls.
    With ``strict=True`` such values raise instead. Color or palette images are converted to
    grayscale first (PIL's ``convert("L")``).

    ``border_width`` (the paper uses 30) marks that many pixels on every side as occupied, so that no
    beam leaves the image. The paper's code used the slices ``[-bw:-1]``, which leave the last row and
    column unmarked; that is a bug and is not reproduced here: all four sides get exactly
    ``border_width`` occupied pixels.

    Raises FileNotFoundError for a missing file and :class:`FloorPlanError` for a file that is not an
    image, is not binary (strict), or has no free pixel.
    """
    path = os.fspath(path)
    if not os.path.isfile(path):
        raise FileNotFoundError(f"floor plan {path}: no such file")
    try:
        with Image.open(path) as img:
            img.load()
            if img.mode == "1":
                pixels = np.asarray(img, dtype=np.uint8) * PNG_WALL
            elif img.mode == "L":
                pixels = np.asarray(img)
            elif img.mode in ("LA", "P", "PA", "RGB", "RGBA"):
                pixels = np.asarray(img.convert("L"))
            else:
                raise FloorPlanError(
                    f"floor plan {path}: image mode {img.mode!r} is not supported; "
                    "save it as an 8-bit grayscale PNG (0 = free, 255 = wall)"
                )
    except UnidentifiedImageError as exc:
        raise FloorPlanError(f"floor plan {path}: not an image file readable by PIL") from exc
    if pixels.ndim != 2 or min(pixels.shape) < SPLINE_DEGREE + 1:
        raise FloorPlanError(f"floor plan {path}: image of shape {pixels.shape} is too small")
    non_binary = (pixels != 0) & (pixels != PNG_WALL)
    if strict and non_binary.any():
        values = np.unique(pixels[non_binary])
        raise FloorPlanError(
            f"floor plan {path}: {int(non_binary.sum())} pixels are neither 0 (free) nor {PNG_WALL} "
            f"(wall), e.g. {values[:5].tolist()}; threshold the image or load with strict=False"
        )
    occupancy = (pixels >= PNG_THRESHOLD).astype(np.float64)
    if border_width:
        occupancy = add_border(occupancy, border_width, name=f"floor plan {path}")
    if not (occupancy == FREE).any():
        raise FloorPlanError(
            f"floor plan {path}: no free pixel (value 0)"
            + (f" after a border of {border_width}" if border_width else "")
        )
    return occupancy


#: The paper's border_width (30 px) over its plan's larger side (2167 px).
PAPER_BORDER_FRACTION = 30 / 2167


def default_border(shape: Sequence[int]) -> int:
    """The paper's border scaled to a plan's larger side: 30 px on its 1608 x 2167 plan."""
    return int(round(PAPER_BORDER_FRACTION * max(shape)))


def add_border(occupancy: np.ndarray, border_width: int, name: str = "occupancy") -> np.ndarray:
    """Copy of ``occupancy`` with ``border_width`` occupied pixels on all four sides."""
    bw = int(border_width)
    if bw != border_width or bw < 0 or 2 * bw >= min(occupancy.shape):
        raise FloorPlanError(
            f"{name}: border_width {border_width!r} must be a non-negative integer below half of "
            f"the smaller side of shape {occupancy.shape}"
        )
    out = np.array(occupancy, dtype=np.float64)
    if bw:
        out[:bw, :] = OCCUPIED
        out[-bw:, :] = OCCUPIED
        out[:, :bw] = OCCUPIED
        out[:, -bw:] = OCCUPIED
    return out


def _as_occupancy(occupancy) -> np.ndarray:
    """The occupancy array of a FloorPlan or array, validated as 2-D and binary."""
    occ = occupancy.occupancy if isinstance(occupancy, FloorPlan) else occupancy
    occ = np.asarray(occ)
    if occ.ndim != 2:
        raise FloorPlanError(f"occupancy must be a 2-D array, got shape {occ.shape}")
    return occ


def save_floorplan(occupancy, path: PathLike) -> None:
    """Write an occupancy grid ({0, 1} or bool; or a FloorPlan) as the paper's 8-bit PNG."""
    occ = _as_occupancy(occupancy)
    if occ.dtype != bool and not np.isin(occ, (FREE, OCCUPIED)).all():
        raise FloorPlanError(
            f"floor plan {os.fspath(path)}: occupancy to save must contain only 0 and 1"
        )
    pixels = np.where(occ.astype(bool), PNG_WALL, 0).astype(np.uint8)
    Image.fromarray(pixels, mode="L").save(os.fspath(path), format="PNG")


# ----------------------------------------------------------------------------------------------
# Density (spec §4.2)


class DensityFunction:
    """Vectorised density f(x, y) of an occupancy grid, in world coordinates.

    The paper's ``RectBivariateSpline(xs, ys, img.T, kx=3, ky=3, s=0)``: an interpolating cubic
    spline, so f equals the occupancy at pixel centres and overshoots [0, 1] slightly near walls.
    Outside the image FITPACK extrapolates; keep queries inside (a border guarantees that for beams).
    """

    def __init__(self, occupancy):
        occ = np.asarray(_as_occupancy(occupancy), dtype=np.float64)
        if min(occ.shape) < SPLINE_DEGREE + 1:
            raise FloorPlanError(f"occupancy of shape {occ.shape} is too small for a cubic spline")
        self.shape = occ.shape
        self.xs, self.ys = grid_axes(occ.shape)
        self.spline = RectBivariateSpline(
            self.xs, self.ys, occ.T, kx=SPLINE_DEGREE, ky=SPLINE_DEGREE, s=0
        )

    def __call__(self, x, y) -> np.ndarray:
        """Density at points (x, y): arrays of any broadcastable shape; returns that shape."""
        x, y = np.broadcast_arrays(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        if x.size == 0:
            return np.zeros(x.shape)
        return self.spline(x.ravel(), y.ravel(), grid=False).reshape(x.shape)

    def at(self, points) -> np.ndarray:
        """Density at (..., 2) world points (x, y); returns shape (...)."""
        points = np.asarray(points, dtype=np.float64)
        return self(points[..., 0], points[..., 1])


def density_function(occupancy) -> DensityFunction:
    """The paper's density callable f(x, y) for an occupancy array or FloorPlan."""
    return DensityFunction(occupancy)


# ----------------------------------------------------------------------------------------------
# Procedural floor plans


def generate_floorplan(
    seed: int = 0,
    size: Tuple[int, int] = (400, 540),
    *,
    margin: int = 12,
    outer_wall: int = 6,
    inner_wall: int = 4,
    corridor_width: int = 30,
    door_width: int = 18,
    min_room: int = 60,
    max_room: int = 150,
    extra_door_probability: float = 0.15,
) -> FloorPlan:
    """A procedural office-like floor plan, deterministic per seed.

    Layout: a rectangular building ``margin`` pixels inside the image (the outside is occupied, as
    in the paper's plan) with ``outer_wall``-thick outer walls; a main corridor across the building
    and one or two cross corridors (all ``corridor_width`` wide, open to each other); the blocks
    between corridors split recursively into rooms (free sides in [min_room, ~max_room]) separated
    by ``inner_wall``-thick walls. Doors of ``door_width`` pixels follow a random spanning tree of the
    room adjacency graph (preferring doors onto corridors), plus extra doors with probability
    ``extra_door_probability`` per remaining wall, so the free space is one connected component
    (checked with ``scipy.ndimage.label``).

    Sizes are in pixels; the defaults suit the default 400 x 540 image (the paper's aspect ratio),
    where the default lidar beam is 108 px and its coarse sample step (2.2 px) is below
    ``inner_wall``, so beams never skip a wall. Keep ``inner_wall`` above that step when changing
    the size. Returns a :class:`FloorPlan` with ``rooms``, ``corridors`` (free rectangles, before
    doors) and ``doors`` (the carved openings).
    """
    rows, cols = int(size[0]), int(size[1])
    rng = np.random.default_rng(seed)
    lo_share = inner_wall - inner_wall // 2  # wall pixels a cell gives up on its top/left side
    hi_share = inner_wall // 2  # ... and on its bottom/right side
    min_cell, max_cell = min_room + inner_wall, max_room + inner_wall
    corridor_cell = corridor_width + inner_wall
    building = (
        margin + outer_wall - lo_share,
        margin + outer_wall - lo_share,
        rows - margin - outer_wall + hi_share,
        cols - margin - outer_wall + hi_share,
    )
    height, width = building[2] - building[0], building[3] - building[1]
    if height < 2 * min_cell + corridor_cell or width < 2 * min_cell + corridor_cell:
        raise ValueError(
            f"generate_floorplan: size {size} is too small for rooms of {min_room} px and a "
            f"{corridor_width} px corridor (need about {2 * min_cell + corridor_cell + 2 * (margin + outer_wall)} px "
            "per side)"
        )
    if door_width + 2 * DOOR_JAMB > min_room:
        raise ValueError(f"generate_floorplan: door_width {door_width} does not fit a {min_room} px room")

    def band_position(start: int, length: int, thickness: int) -> int:
        """A corridor start in the central band that leaves at least min_cell on both sides."""
        first, last = start + min_cell, start + length - min_cell - thickness
        low = min(max(first, start + int(CORRIDOR_BAND[0] * length)), last)
        high = max(min(last, start + int(CORRIDOR_BAND[1] * length) - thickness), low)
        return int(rng.integers(low, high + 1))

    R0, C0, R1, C1 = building
    main_r = band_position(R0, height, corridor_cell)
    cells: List[_Cell] = [_Cell((main_r, C0, main_r + corridor_cell, C1), "corridor")]
    above = rng.random() < CROSS_CORRIDOR_PROBABILITY
    below = rng.random() < CROSS_CORRIDOR_PROBABILITY
    if not (above or below):
        above, below = (True, False) if rng.random() < 0.5 else (False, True)
    blocks: List[Rect] = []
    for present, (b0, b1) in ((above, (R0, main_r)), (below, (main_r + corridor_cell, R1))):
        if present:
            cross_c = band_position(C0, width, corridor_cell)
            cells.append(_Cell((b0, cross_c, b1, cross_c + corridor_cell), "corridor"))
            blocks += [(b0, C0, b1, cross_c), (b0, cross_c + corridor_cell, b1, C1)]
        else:
            blocks.append((b0, C0, b1, C1))
    for block in blocks:
        cells += [_Cell(r, "room") for r in _split_rect(block, min_cell, max_cell, rng)]
    for cell in cells:
        r0, c0, r1, c1 = cell.rect
        cell.free = (r0 + lo_share, c0 + lo_share, r1 - hi_share, c1 - hi_share)

    occupancy = np.full((rows, cols), OCCUPIED)
    for cell in cells:
        r0, c0, r1, c1 = cell.free
        occupancy[r0:r1, c0:c1] = FREE

    # Door candidates and a random spanning tree over them. BSP siblings can meet along a short
    # stretch of wall; a door there gets thinner jambs and a penalty, so the tree avoids it if it can.
    graph = nx.Graph()
    graph.add_nodes_from(range(len(cells)))
    walls = {}
    for i, j, axis, lo, hi, w0, w1 in _shared_walls(cells):
        kind = "-".join(sorted((cells[i].kind, cells[j].kind), reverse=True))
        if kind != "corridor-corridor" and hi - lo < door_width:
            continue
        weight = EDGE_WEIGHT[kind] + rng.random()
        if kind != "corridor-corridor" and hi - lo < door_width + 2 * DOOR_JAMB:
            weight += NARROW_DOOR_PENALTY
        walls[(i, j)] = (axis, lo, hi, w0, w1, kind)
        graph.add_edge(i, j, weight=weight)
    if not nx.is_connected(graph):  # cannot happen for BSP tilings of the corridor blocks
        raise RuntimeError(f"generate_floorplan(seed={seed}, size={size}): rooms cannot all get doors")
    tree = nx.minimum_spanning_tree(graph)
    doors: List[Rect] = []

    def carve(edge) -> None:
        axis, lo, hi, w0, w1, kind = walls[edge]
        if kind != "corridor-corridor":
            jamb = min(DOOR_JAMB, (hi - lo - door_width) // 2)
            lo = int(rng.integers(lo + jamb, hi - jamb - door_width + 1))
            hi = lo + door_width
        rect = _opening(axis, lo, hi, w0, w1)
        occupancy[rect[0]:rect[2], rect[1]:rect[3]] = FREE
        doors.append(rect)

    for edge in sorted(walls):
        if tree.has_edge(*edge) or rng.random() < extra_door_probability:
            carve(edge)

    labels, count = ndimage.label(occupancy == FREE)
    if count != 1:  # the spanning tree connects every cell; fail loudly rather than return a bad plan
        raise RuntimeError(
            f"generate_floorplan(seed={seed}, size={size}): free space has {count} components"
        )
    return FloorPlan(
        occupancy=occupancy,
        rooms=[c.free for c in cells if c.kind == "room"],
        corridors=[c.free for c in cells if c.kind == "corridor"],
        doors=doors,
    )
