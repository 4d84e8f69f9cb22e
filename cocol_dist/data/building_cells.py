"""The pieces a procedural floor plan is cut into (for :func:`cocol_dist.data.floorplan.generate_floorplan`):
a recursive binary space partition of a block into room cells, the walls two cells share, and the
rectangle a door opens in such a wall."""

from __future__ import annotations

from dataclasses import dataclass
from typing import List, Tuple

import numpy as np

#: (r0, c0, r1, c1): half-open pixel bounds, i.e. ``occupancy[r0:r1, c0:c1]``.
Rect = Tuple[int, int, int, int]
#: Probability that a block smaller than max_room in both directions is not split further.
BSP_STOP_PROBABILITY = 0.4


@dataclass
class _Cell:
    """A tile of the building: its bounds include its share of the surrounding walls."""

    rect: Rect
    kind: str  # "room" or "corridor"
    free: Rect = (0, 0, 0, 0)


def _split_rect(rect: Rect, min_cell: int, max_cell: int, rng: np.random.Generator) -> List[Rect]:
    """Recursive binary space partition of a block into room cells of side in [min_cell, ~max_cell]."""
    r0, c0, r1, c1 = rect
    h, w = r1 - r0, c1 - c0
    can_split = {0: h >= 2 * min_cell, 1: w >= 2 * min_cell}
    too_big = h > max_cell or w > max_cell
    if not any(can_split.values()) or (not too_big and rng.random() < BSP_STOP_PROBABILITY):
        return [rect]
    if can_split[0] and can_split[1]:
        axis = 0 if h > w else 1 if w > h else int(rng.integers(2))
    else:
        axis = 0 if can_split[0] else 1
    size = h if axis == 0 else w
    cut = int(rng.integers(min_cell, size - min_cell + 1))
    if axis == 0:
        halves = [(r0, c0, r0 + cut, c1), (r0 + cut, c0, r1, c1)]
    else:
        halves = [(r0, c0, r1, c0 + cut), (r0, c0 + cut, r1, c1)]
    return [leaf for half in halves for leaf in _split_rect(half, min_cell, max_cell, rng)]


def _shared_walls(cells: List[_Cell]):
    """(i, j, axis, lo, hi, wall0, wall1) for every pair of cells that share a wall.

    axis 1: a vertical wall (columns wall0:wall1) with free rows lo:hi on both sides; axis 0: a
    horizontal wall (rows wall0:wall1) with free columns lo:hi on both sides.
    """
    out = []
    for i, a in enumerate(cells):
        for j in range(i + 1, len(cells)):
            b = cells[j]
            for p, q in ((a, b), (b, a)):  # p left of / above q
                if p.rect[3] == q.rect[1]:
                    lo, hi = max(p.free[0], q.free[0]), min(p.free[2], q.free[2])
                    if hi > lo:
                        out.append((i, j, 1, lo, hi, p.free[3], q.free[1]))
                if p.rect[2] == q.rect[0]:
                    lo, hi = max(p.free[1], q.free[1]), min(p.free[3], q.free[3])
                    if hi > lo:
                        out.append((i, j, 0, lo, hi, p.free[2], q.free[0]))
    return out


def _opening(axis: int, lo: int, hi: int, wall0: int, wall1: int) -> Rect:
    return (wall0, lo, wall1, hi) if axis == 0 else (lo, wall0, hi, wall1)
