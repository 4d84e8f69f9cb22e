"""The paper's 2-D lidar simulator (experiment spec §4.2, ``Lidar2D``), vectorised over poses.

A scan from pose p casts ``beams`` rays at angles linspace(-pi, pi, beams, endpoint=False), each
``beam_length`` long (default 0.2 * max(nx, ny)). Per ray:

1. coarse search: ``coarse_samples`` points from p to p + beam (both included); the hit is the
   first with density >= ``threshold``;
2. no hit: ``samples_per_beam`` evenly spaced points from p to p + beam;
3. hit: ``fine_samples`` points from the last free coarse point to the coarse hit; the first with
   density >= threshold is the collision point c; the ray's points are p + t**f (c - p) with
   t = linspace(0, 1, samples_per_beam) and f = ``sample_exponent`` (1: uniform). p and c are
   included, and c is labelled occupied.

Labels are the density rounded to {0, 1}, computed as density >= threshold (the same as the paper's
``rint`` except at exactly 0.5, and immune to the spline's overshoot above 1.5 or below -0.5).
A scan is ``beams * samples_per_beam`` rows (x, y, label), beam after beam: 500 rows by default.

:meth:`Lidar2D.scan` handles all poses and beams of a trajectory at once, evaluating the spline in
batches of :data:`POSES_PER_BATCH` poses; the coarse search stops early per beam (same result).
Nearly all the time is FITPACK's spline evaluation, whose cost grows with the image size. Measured
on one core of this project's 2-core machine, 2,500 trajectory poses take about 1.0 s on a
generated 400 x 540 plan and about 2.5 s on a paper-sized 1608 x 2167 plan (1.4 s and 3.8 s when
all 50 coarse samples are evaluated).

:func:`random_free_poses` draws the validation poses of spec §4.8.
"""

from __future__ import annotations

from typing import Optional, Union

import numpy as np

from .floorplan import DensityFunction, FloorPlan, density_function

__all__ = [
    "BEAMS",
    "SAMPLES_PER_BEAM",
    "BEAM_LENGTH_FRACTION",
    "COARSE_SAMPLES",
    "FINE_SAMPLES",
    "THRESHOLD",
    "Lidar2D",
    "random_free_poses",
]

BEAMS = 20
SAMPLES_PER_BEAM = 25
#: Default beam length as a fraction of the larger image side (paper: 0.2 * 2167 = 433.4 px).
BEAM_LENGTH_FRACTION = 0.2
COARSE_SAMPLES = 50
FINE_SAMPLES = 3
#: Density at or above which a point is a wall (beam stop, label 1, pose rejected).
THRESHOLD = 0.5
#: Poses evaluated together: 512 poses x 20 beams x 50 samples is about 8 MB of coordinates.
POSES_PER_BATCH = 512
#: Coarse samples evaluated per step of the early-stopping hit search.
COARSE_BLOCK = 8
#: Upper bound on rejection-sampling rounds in random_free_poses (each draws `count` candidates).
MAX_REJECTION_ROUNDS = 1000


def _density_of(source) -> DensityFunction:
    if isinstance(source, DensityFunction):
        return source
    if isinstance(source, Lidar2D):
        return source.density
    return density_function(source)


class Lidar2D:
    """The paper's lidar on an occupancy grid (array or FloorPlan) or a prebuilt DensityFunction.

    Attributes: ``density`` (the spline callable), ``xs``, ``ys``, ``nx``, ``ny``, ``beam_length``
    (pixels), ``angles`` (radians), ``points_per_scan`` (= beams * samples_per_beam).
    """

    def __init__(
        self,
        occupancy: Union[np.ndarray, FloorPlan, DensityFunction],
        beams: int = BEAMS,
        samples_per_beam: int = SAMPLES_PER_BEAM,
        beam_length: Optional[float] = None,
        coarse_samples: int = COARSE_SAMPLES,
        fine_samples: int = FINE_SAMPLES,
        threshold: float = THRESHOLD,
        sample_exponent: float = 1.0,
    ):
        if beams < 1 or samples_per_beam < 2 or coarse_samples < 2 or fine_samples < 2:
            raise ValueError(
                "Lidar2D: need beams >= 1 and samples_per_beam, coarse_samples, fine_samples >= 2"
            )
        self.density = _density_of(occupancy)
        self.ny, self.nx = self.density.shape
        self.xs, self.ys = self.density.xs, self.density.ys
        self.beam_length = (
            BEAM_LENGTH_FRACTION * max(self.nx, self.ny) if beam_length is None else float(beam_length)
        )
        if self.beam_length <= 0:
            raise ValueError(f"Lidar2D: beam_length must be positive, got {beam_length}")
        self.beams = int(beams)
        self.samples_per_beam = int(samples_per_beam)
        self.coarse_samples = int(coarse_samples)
        self.fine_samples = int(fine_samples)
        self.threshold = float(threshold)
        self.sample_exponent = float(sample_exponent)
        self.angles = np.linspace(-np.pi, np.pi, self.beams, endpoint=False)
        #: (beams, 2) full-length beam vectors.
        self.beam_vectors = self.beam_length * np.stack([np.cos(self.angles), np.sin(self.angles)], axis=1)
        self._t_coarse = np.linspace(0.0, 1.0, self.coarse_samples)
        self._t_fine = np.linspace(0.0, 1.0, self.fine_samples)
        self._t_uniform = np.linspace(0.0, 1.0, self.samples_per_beam)
        self._t_hit = self._t_uniform ** self.sample_exponent

    @property
    def points_per_scan(self) -> int:
        return self.beams * self.samples_per_beam

    def check_free(self, poses) -> np.ndarray:
        """(P, 2) float poses; ValueError naming the first pose whose density is >= threshold."""
        poses = np.asarray(poses, dtype=np.float64)
        if poses.ndim == 1:
            poses = poses.reshape(1, -1)
        if poses.ndim != 2 or poses.shape[1] != 2:
            raise ValueError(f"Lidar2D.scan: poses must have shape (P, 2), got {poses.shape}")
        if not np.isfinite(poses).all():
            raise ValueError("Lidar2D.scan: poses contain NaN or infinity")
        dens = self.density(poses[:, 0], poses[:, 1])
        bad = np.flatnonzero(dens >= self.threshold)
        if bad.size:
            k = int(bad[0])
            raise ValueError(
                f"Lidar2D.scan: pose {k} (x={poses[k, 0]:.2f}, y={poses[k, 1]:.2f}) is inside a wall "
                f"or outside the building (density {dens[k]:.3f} >= {self.threshold}); "
                f"{bad.size} of {len(poses)} poses are not free"
            )
        return poses

    def scan(self, poses) -> np.ndarray:
        """Scan from every pose: (P, 2) world (x, y), or one (2,) pose -> (P, beams*samples, 3)."""
        poses = self.check_free(poses)
        out = np.empty((len(poses), self.points_per_scan, 3))
        for start in range(0, len(poses), POSES_PER_BATCH):
            stop = start + POSES_PER_BATCH
            out[start:stop] = self._scan_batch(poses[start:stop])
        return out

    def _first_hits(self, poses: np.ndarray) -> np.ndarray:
        """(P, B) index of the first coarse sample with density >= threshold, 0 where none.

        Sample 0 is the pose itself (free), so the search starts at 1 and runs in blocks of
        COARSE_BLOCK samples along the beam, continuing only for beams without a hit yet. That gives
        the same index as evaluating all coarse samples (the paper's argmax) with about half the
        spline evaluations, which are nearly all of a scan's cost.
        """
        first = np.zeros((len(poses), self.beams), dtype=np.intp)
        pose_idx, beam_idx = np.divmod(np.arange(first.size), self.beams)
        for start in range(1, self.coarse_samples, COARSE_BLOCK):
            t = self._t_coarse[start: start + COARSE_BLOCK]
            points = poses[pose_idx, None, :] + t[None, :, None] * self.beam_vectors[beam_idx, None, :]
            hit = self.density.at(points) >= self.threshold  # (active, block)
            found = hit.any(axis=1)
            first[pose_idx[found], beam_idx[found]] = start + np.argmax(hit[found], axis=1)
            pose_idx, beam_idx = pose_idx[~found], beam_idx[~found]
            if pose_idx.size == 0:
                break
        return first

    def _scan_batch(self, poses: np.ndarray) -> np.ndarray:
        P, B = len(poses), self.beams
        first = self._first_hits(poses)
        hit = first > 0
        end = poses[:, None, :] + self.beam_vectors[None, :, :]  # (P, B, 2): no-hit end points
        if hit.any():
            p_idx, b_idx = np.nonzero(hit)
            k = first[p_idx, b_idx][:, None]
            beam = self.beam_vectors[b_idx]
            last_free = poses[p_idx] + self._t_coarse[k - 1] * beam  # (H, 2)
            coarse_hit = poses[p_idx] + self._t_coarse[k] * beam
            fine = last_free[:, None, :] + self._t_fine[None, :, None] * (coarse_hit - last_free)[:, None, :]
            fine_idx = np.argmax(self.density.at(fine) >= self.threshold, axis=1)
            end[p_idx, b_idx] = fine[np.arange(len(fine)), fine_idx]
        t = np.where(hit[:, :, None], self._t_hit[None, None, :], self._t_uniform[None, None, :])
        points = poses[:, None, None, :] + t[..., None] * (end - poses[:, None, :])[:, :, None, :]
        labels = (self.density.at(points) >= self.threshold).astype(np.float64)
        return np.concatenate([points, labels[..., None]], axis=-1).reshape(P, B * self.samples_per_beam, 3)


def random_free_poses(
    occupancy_or_density, count: int, rng: np.random.Generator, threshold: float = THRESHOLD
) -> np.ndarray:
    """``count`` random free poses (count, 2), as the paper's validation set (spec §4.8).

    x is drawn uniformly (with replacement) from the xs grid values and y independently from the ys
    values; candidates with density >= threshold (walls, outside) are rejected. Accepts an
    occupancy array, a FloorPlan, a DensityFunction or a Lidar2D. Deterministic given ``rng``.
    """
    density = _density_of(occupancy_or_density)
    if count < 0:
        raise ValueError(f"random_free_poses: count must be >= 0, got {count}")
    found, total = [], 0
    for _ in range(MAX_REJECTION_ROUNDS):
        if total >= count:
            break
        x = rng.choice(density.xs, count)
        y = rng.choice(density.ys, count)
        keep = density(x, y) < threshold
        found.append(np.stack([x[keep], y[keep]], axis=1))
        total += int(keep.sum())
    else:
        if total < count:
            raise ValueError(
                f"random_free_poses: found only {total} of {count} free poses in "
                f"{MAX_REJECTION_ROUNDS} rounds; the map is (almost) entirely occupied"
            )
    return np.concatenate(found, axis=0)[:count] if found else np.zeros((0, 2))
