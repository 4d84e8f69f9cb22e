"""MNIST for the decentralized experiments (experiment spec §3.1 and §3.6).

Depends only on the standard library, numpy and torch (tqdm, if importable,
draws the download progress bar).

* :func:`read_idx` reads a gzip-compressed or raw IDX file and validates it.
* :func:`download` fetches the four official files from a mirror into a cache
  directory (temp file, MD5 check, atomic rename; falls back to the next mirror).
* :func:`load` returns an :class:`MNISTData`:

  - all four files present: the full dataset, 60,000 train images, and the
    official 10,000-image test set used as the validation set, as in the paper;
  - only the two ``t10k-*`` files present (the offline case on these machines,
    ``../shared/data/mnist``): a seeded, stratified train/validation split of
    the 10,000 test images. ``MNISTData.source`` says which one was used.

* :func:`normalize` applies ToTensor + Normalize(0.1307, 0.3081).
* :func:`split_one_class`, :func:`split_two_classes`, :func:`split_iid` (and
  :data:`SPLITS` / :func:`make_split`) partition a label array among robots.

Every data problem raises :class:`MNISTError` (a ``ValueError``) with a
one-line message naming the file, what is wrong and what to do.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence

import numpy as np
import torch

from .mnist_files import (FILES, IMAGE_SHAPE, MD5S, MEAN, MIRRORS, NUM_CLASSES, OFFLINE_HINT, STD, TEST_IMAGES,
                          TEST_LABELS, TRAIN_IMAGES, TRAIN_LABELS, MNISTError, PathLike, _corrupt, _download,
                          _is_cache, _read_idx, default_cache_dir, download, md5sum, read_idx, verify_md5, write_idx)

__all__ = [
    "MNISTError",
    "MNISTData",
    "TRAIN_IMAGES",
    "TRAIN_LABELS",
    "TEST_IMAGES",
    "TEST_LABELS",
    "FILES",
    "MD5S",
    "MIRRORS",
    "MEAN",
    "STD",
    "NUM_CLASSES",
    "default_cache_dir",
    "read_idx",
    "write_idx",
    "md5sum",
    "verify_md5",
    "download",
    "load",
    "stratified_split",
    "normalize",
    "split_one_class",
    "split_two_classes",
    "split_iid",
    "SPLITS",
    "make_split",
]

# ----------------------------------------------------------------------------
# Loading
# ----------------------------------------------------------------------------


@dataclass
class MNISTData:
    """Images are uint8 ``(N, 28, 28)`` tensors, labels int64 ``(N,)`` tensors."""

    train_images: torch.Tensor
    train_labels: torch.Tensor
    val_images: torch.Tensor
    val_labels: torch.Tensor
    source: str
    data_dir: Path
    full: bool

    @property
    def n_train(self) -> int:
        return int(self.train_labels.shape[0])

    @property
    def n_val(self) -> int:
        return int(self.val_labels.shape[0])


def _find(data_dir: Path, name: str) -> Optional[Path]:
    """The ``.gz`` file, or an uncompressed copy with the ``.gz`` stripped."""
    for cand in (data_dir / name, data_dir / name[: -len(".gz")]):
        if cand.is_file():
            return cand
    return None


def _read_pair(img_path: Path, lbl_path: Path, sums: Mapping[str, str], cache: bool = False) -> tuple:
    """Both files read and checked first (a damaged file is named with what is wrong with it), then
    their MD5s (a readable file that is not the official one is named as such)."""
    images = _read_idx(img_path, cache)
    labels = _read_idx(lbl_path, cache)
    if images.ndim != 3 or images.shape[1:] != IMAGE_SHAPE or images.dtype != np.uint8:
        raise _corrupt(img_path, f"expected uint8 Nx28x28 images, got {images.dtype} {images.shape}", cache)
    if labels.ndim != 1 or labels.dtype != np.uint8:
        raise _corrupt(lbl_path, f"expected uint8 N labels, got {labels.dtype} {labels.shape}", cache)
    if labels.shape[0] != images.shape[0]:
        raise _corrupt(
            lbl_path, f"{labels.shape[0]} labels but {images.shape[0]} images in {img_path.name}", cache
        )
    if labels.size and labels.max() >= NUM_CLASSES:
        raise _corrupt(lbl_path, f"label {int(labels.max())} out of range 0..9", cache)
    for p in (img_path, lbl_path):
        md5 = sums.get(p.name)  # only the published .gz names carry checksums
        if md5 is not None and not verify_md5(p, md5):
            raise _corrupt(p, f"readable, but its MD5 {md5sum(p)} is not the official file's {md5} "
                              "(another version, or re-compressed?)", cache)
    return images, labels.astype(np.int64)


def stratified_split(labels: np.ndarray, val_fraction: float, seed: int = 0) -> tuple:
    """Seeded stratified split: ``(train_idx, val_idx)``, both sorted ascending.

    The validation size is ``round(len(labels) * val_fraction)``. Each class
    contributes ``floor(n_c * val_fraction)`` images plus, by largest fractional
    remainder (ties: lower class first), one more until the total is reached,
    so every class is split with the same fraction up to one image. Which
    images go to validation is drawn with ``numpy.random.default_rng(seed)``.
    """
    labels = np.asarray(labels)
    if not 0.0 < val_fraction < 1.0:
        raise ValueError(f"val_fraction must be in (0, 1), got {val_fraction}")
    classes, counts = np.unique(labels, return_counts=True)
    exact = counts * val_fraction
    n_val_c = np.floor(exact).astype(np.int64)
    short = int(round(len(labels) * val_fraction)) - int(n_val_c.sum())
    if short > 0:
        order = np.argsort(-(exact - n_val_c), kind="stable")
        n_val_c[order[:short]] += 1
    rng = np.random.default_rng(seed)
    val_parts = []
    for c, k in zip(classes, n_val_c):
        idx = np.flatnonzero(labels == c)
        val_parts.append(rng.permutation(idx)[:k])
    val_idx = np.sort(np.concatenate(val_parts)) if val_parts else np.zeros(0, np.int64)
    mask = np.ones(len(labels), dtype=bool)
    mask[val_idx] = False
    return np.flatnonzero(mask), val_idx


def load(
    data_dir: Optional[PathLike] = None,
    download: bool = False,
    val_fraction: float = 1 / 6,
    seed: int = 0,
    checksums: Optional[Mapping[str, str]] = None,
    mirrors: Sequence[str] = MIRRORS,
    progress: bool = True,
) -> MNISTData:
    """Load MNIST from ``data_dir`` (default: :func:`default_cache_dir`).

    * All four files: the full dataset; validation = the official test set
      (as the paper does); ``full=True``. ``val_fraction``/``seed`` unused.
    * Only ``t10k-*``: :func:`stratified_split` of the 10k test images with
      ``val_fraction`` and ``seed``; ``full=False``; ``source`` says so.
    * ``download=True``: missing (or corrupt) files are downloaded first.

    ``checksums`` defaults to :data:`MD5S`; pass ``{}`` to skip MD5 checks.
    """
    ddir = Path(data_dir).expanduser() if data_dir is not None else default_cache_dir()
    sums = MD5S if checksums is None else checksums
    if download:
        _download(ddir, mirrors=mirrors, progress=progress, checksums=sums)
    found = {name: _find(ddir, name) for name in FILES}
    cache = _is_cache(ddir)  # a bad file in the download cache may be deleted; in the user's own folder, not
    train_images, train_labels, test_images, test_labels = (
        found[name] for name in (TRAIN_IMAGES, TRAIN_LABELS, TEST_IMAGES, TEST_LABELS))

    if train_images and train_labels and test_images and test_labels:
        tr_x, tr_y = _read_pair(train_images, train_labels, sums, cache)
        va_x, va_y = _read_pair(test_images, test_labels, sums, cache)
        source = (
            f"full MNIST: {len(tr_y)} train / {len(va_y)} test "
            "(validation = official test set)"
        )
        full = True
    elif test_images and test_labels:
        x, y = _read_pair(test_images, test_labels, sums, cache)
        tr_idx, va_idx = stratified_split(y, val_fraction, seed)
        tr_x, tr_y, va_x, va_y = x[tr_idx], y[tr_idx], x[va_idx], y[va_idx]
        source = (
            f"offline: only the {_count(len(y))} test set was found in {ddir}; seeded stratified "
            f"split {len(tr_y)} train / {len(va_y)} validation (seed {seed})"
        )
        full = False
    else:
        present = [n for n, p in found.items() if p]
        extra = (f" (found only {', '.join(present)})" if present
                 else "" if ddir.is_dir() else " (no such directory)")
        todo = ("pass --download (needs internet) or --data-dir pointing to them" if cache else
                "point --data-dir at the directory that holds them, or leave --data-dir out to use the "
                "download cache")
        raise MNISTError(
            f"no MNIST files in {ddir}{extra}: expected train-*/t10k-* IDX files; {todo} (offline here: "
            f"{OFFLINE_HINT} holds the 10k test set)"
        )
    return MNISTData(
        train_images=torch.from_numpy(np.ascontiguousarray(tr_x)),
        train_labels=torch.from_numpy(np.ascontiguousarray(tr_y)),
        val_images=torch.from_numpy(np.ascontiguousarray(va_x)),
        val_labels=torch.from_numpy(np.ascontiguousarray(va_y)),
        source=source,
        data_dir=ddir,
        full=full,
    )


def _count(n: int) -> str:
    return f"{n // 1000}k" if n % 1000 == 0 and n else str(n)


def normalize(images, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """uint8 images ``(N, 28, 28)`` (or ``(N, 1, 28, 28)``) -> ``(N, 1, 28, 28)`` floats.

    ``x / 255`` then ``(x - 0.1307) / 0.3081``: torchvision ToTensor + Normalize.
    """
    x = torch.as_tensor(images)
    if x.ndim == 3:
        x = x.unsqueeze(1)
    if x.ndim != 4 or x.shape[1] != 1:
        raise ValueError(f"expected (N, 28, 28) or (N, 1, 28, 28) images, got {tuple(x.shape)}")
    x = x.to(dtype) / 255.0
    return (x - MEAN) / STD


# ----------------------------------------------------------------------------
# Splits among robots: lists of sorted int64 index arrays, one per robot
# ----------------------------------------------------------------------------


def _labels_np(labels) -> np.ndarray:
    if isinstance(labels, torch.Tensor):
        labels = labels.detach().cpu().numpy()
    arr = np.asarray(labels)
    if arr.ndim != 1:
        raise ValueError(f"labels must be 1-D, got shape {arr.shape}")
    return arr


def _check_n(n_robots: int, n_items: int) -> int:
    n = int(n_robots)
    if n != n_robots or n < 1:
        raise ValueError(f"number of robots must be a positive integer, got {n_robots}")
    if n > n_items:
        raise ValueError(f"cannot split {n_items} samples among {n} robots")
    return n


def split_one_class(labels, n_robots: int) -> List[np.ndarray]:
    """Paper "hetero" split (§3.1): classes 0..9 in ``n`` consecutive groups of ``10/n``.

    ``n`` must divide 10 (1, 2, 5 or 10). With ``n = 10`` robot ``i`` holds
    exactly the images of digit ``i``; with ``n = 5`` robot ``i`` holds digits
    ``2i`` and ``2i + 1``. Each robot gets every image of its classes.
    """
    y = _labels_np(labels)
    n = int(n_robots)
    if n != n_robots or n < 1 or NUM_CLASSES % n:
        raise ValueError(
            f"one-class split needs N dividing 10 (N=10: one digit per robot), got N={n_robots}; "
            "use --split two-classes for other N"
        )
    per = NUM_CLASSES // n
    return [
        np.flatnonzero((y >= g * per) & (y < (g + 1) * per)).astype(np.int64) for g in range(n)
    ]


def split_two_classes(labels, n_robots: int) -> List[np.ndarray]:
    """Scaling-experiment split, "at most two classes per robot" (§3.6).

    Stable argsort of the indices by label, then ``n`` contiguous chunks with
    ``np.array_split`` semantics: sizes differ by at most one, the first
    ``len % n`` chunks get the extra sample. Replicated faithfully: the "at
    most two" only holds when chunks are no larger than the smallest class.
    On the 60k training set N = 20, 50, 100 give 1-2 classes per robot, but
    N = 10 (chunks of 6000) gives chunk 6 three classes (17 images of digit 5,
    5918 of 6, 65 of 7). The paper used ``torch.argsort`` (not stable); the
    class counts per chunk are the same, only the particular indices differ.
    """
    y = _labels_np(labels)
    n = _check_n(n_robots, len(y))
    order = np.argsort(y, kind="stable")
    return [np.sort(chunk).astype(np.int64) for chunk in np.array_split(order, n)]


def split_iid(labels, n_robots: int, seed: int = 0) -> List[np.ndarray]:
    """Seeded random permutation (``default_rng(seed)``) cut into ``n`` near-equal chunks."""
    y = _labels_np(labels)
    n = _check_n(n_robots, len(y))
    perm = np.random.default_rng(seed).permutation(len(y))
    return [np.sort(chunk).astype(np.int64) for chunk in np.array_split(perm, n)]


SPLITS: Dict[str, Callable[..., List[np.ndarray]]] = {
    "one-class": lambda labels, n, seed=0: split_one_class(labels, n),
    "two-classes": lambda labels, n, seed=0: split_two_classes(labels, n),
    "iid": lambda labels, n, seed=0: split_iid(labels, n, seed),
}


def make_split(name: str, labels, n_robots: int, seed: int = 0) -> List[np.ndarray]:
    """Dispatch to a split by name (one of :data:`SPLITS`); ``seed`` is used by "iid" only."""
    try:
        fn = SPLITS[name]
    except KeyError:
        raise ValueError(f"unknown split {name!r}; choose one of {', '.join(SPLITS)}") from None
    return fn(labels, n_robots, seed)
