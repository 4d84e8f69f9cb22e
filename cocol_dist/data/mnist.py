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

import gzip
import hashlib
import http.client
import os
import sys
import tempfile
import urllib.error
import urllib.request
import zlib
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np
import torch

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

PathLike = Union[str, "os.PathLike[str]"]

TRAIN_IMAGES = "train-images-idx3-ubyte.gz"
TRAIN_LABELS = "train-labels-idx1-ubyte.gz"
TEST_IMAGES = "t10k-images-idx3-ubyte.gz"
TEST_LABELS = "t10k-labels-idx1-ubyte.gz"
FILES = (TRAIN_IMAGES, TRAIN_LABELS, TEST_IMAGES, TEST_LABELS)

#: MD5 of the gzip files, as the standard MNIST mirrors publish them.
MD5S: Dict[str, str] = {
    TRAIN_IMAGES: "f68b3c2dcbeaaa9fbdd348bbdeb94873",
    TRAIN_LABELS: "d53e105ee54ea40749a09fcbcd1e9432",
    TEST_IMAGES: "9fb629c4189551a2d022fa330f9573f3",
    TEST_LABELS: "ec29112dd5afa0611ce80d1b7f02629c",
}

MIRRORS = (
    "https://ossci-datasets.s3.amazonaws.com/mnist/",
    "https://storage.googleapis.com/cvdf-datasets/mnist/",
)

#: torchvision ``Normalize((0.1307,), (0.3081,))`` as used by the paper.
MEAN = 0.1307
STD = 0.3081
NUM_CLASSES = 10
IMAGE_SHAPE = (28, 28)

OFFLINE_HINT = "../shared/data/mnist"

# IDX type codes -> big-endian numpy dtypes.
_IDX_DTYPES: Dict[int, np.dtype] = {
    0x08: np.dtype(">u1"),
    0x09: np.dtype(">i1"),
    0x0B: np.dtype(">i2"),
    0x0C: np.dtype(">i4"),
    0x0D: np.dtype(">f4"),
    0x0E: np.dtype(">f8"),
}
_IDX_CODES = {dt.newbyteorder("="): code for code, dt in _IDX_DTYPES.items()}


class MNISTError(ValueError):
    """Missing, corrupt or unusable MNIST data (one-line, actionable message)."""


def default_cache_dir() -> Path:
    """``$COCOL_DIST_DATA`` (the MNIST directory itself) or ``~/.cache/cocol_dist/mnist``."""
    env = os.environ.get("COCOL_DIST_DATA")
    if env:
        return Path(env).expanduser()
    return Path("~/.cache/cocol_dist/mnist").expanduser()


def _official_name(path: Path) -> Optional[str]:
    name = path.name if path.name in FILES else path.name + ".gz"
    return name if name in FILES else None


def _fix_hint(path: Path, cache: bool = False) -> str:
    """What to do about a bad file. In the download cache (ours) it can go: a run with internet
    downloads it afresh. In a directory of the user's own (``--data-dir``) nothing is deleted or
    downloaded for them: they replace the file or point elsewhere."""
    if cache:
        return (f"delete {path} and run again online: it is downloaded afresh (checksum verified); offline, "
                f"pass --data-dir DIR holding intact copies ({OFFLINE_HINT} holds the 10k test set)")
    name = _official_name(path)
    source = f" (the official {name}: {MIRRORS[0]}{name})" if name else ""
    return f"replace it with an intact copy{source}, or pass --data-dir another directory"


def _corrupt(path: Path, what: str, cache: bool = False) -> MNISTError:
    return MNISTError(f"{path}: {what}; {_fix_hint(path, cache)}")


def _is_cache(directory: Path) -> bool:
    try:
        return directory.expanduser().resolve() == default_cache_dir().resolve()
    except OSError:
        return False


# ----------------------------------------------------------------------------
# IDX files
# ----------------------------------------------------------------------------


def read_idx(path: PathLike) -> np.ndarray:
    """Read an IDX file (gzip-compressed or raw) into a native-endian array.

    The header is ``0x00 0x00 <dtype code> <ndim>`` followed by ``ndim``
    big-endian uint32 dimensions; the payload must be exactly
    ``prod(dims) * itemsize`` bytes. A file whose name ends in ``.gz`` must be
    gzip-compressed; other files are decompressed if they start with the gzip
    magic and read raw otherwise. Any problem raises :class:`MNISTError`.
    """
    return _read_idx(Path(path), cache=False)


def _read_idx(path: Path, cache: bool) -> np.ndarray:
    try:
        data = path.read_bytes()
    except OSError as e:
        raise MNISTError(f"{path}: cannot read ({e.strerror or e}); check the file's permissions, "
                         f"or {_fix_hint(path, cache)}") from None
    is_gzip = data[:2] == b"\x1f\x8b"
    if path.name.endswith(".gz") and not is_gzip:
        raise _corrupt(path, "not a gzip file (bad gzip magic)", cache)
    if is_gzip:
        try:
            data = gzip.decompress(data)
        except (OSError, EOFError, zlib.error) as e:  # BadGzipFile is an OSError
            msg = str(e) or type(e).__name__
            raise _corrupt(path, f"corrupt or truncated gzip data ({msg}; an interrupted download or copy?)",
                           cache) from None
    return _parse_idx(data, path, cache)


def _parse_idx(data: bytes, path: Path, cache: bool = False) -> np.ndarray:
    if len(data) < 4:
        raise _corrupt(path, f"too short for an IDX header ({len(data)} bytes)", cache)
    if data[0] != 0 or data[1] != 0:
        raise _corrupt(path, f"bad IDX magic {data[:4].hex()} (expected 0000<type><ndim>): not an IDX file", cache)
    code, ndim = data[2], data[3]
    if code not in _IDX_DTYPES:
        raise _corrupt(path, f"unknown IDX data type 0x{code:02x}", cache)
    if ndim == 0:
        raise _corrupt(path, "IDX header declares 0 dimensions", cache)
    header = 4 + 4 * ndim
    if len(data) < header:
        raise _corrupt(path, f"truncated IDX header ({len(data)} of {header} bytes)", cache)
    dims = tuple(int(d) for d in np.frombuffer(data, dtype=">u4", count=ndim, offset=4))
    dtype = _IDX_DTYPES[code]
    expected = int(np.prod(dims, dtype=np.int64)) * dtype.itemsize
    actual = len(data) - header
    shape = "x".join(map(str, dims))
    if actual < expected:
        raise _corrupt(path, f"truncated: dims {shape} need {expected} data bytes, file has {actual}", cache)
    if actual > expected:
        raise _corrupt(
            path, f"wrong dims: header says {shape} ({expected} data bytes) but file has {actual}", cache
        )
    arr = np.frombuffer(data, dtype=dtype, offset=header).reshape(dims)
    return arr.astype(dtype.newbyteorder("="), copy=True)  # native order, writable


def write_idx(path: PathLike, array: np.ndarray, compress: Optional[bool] = None) -> Path:
    """Write ``array`` as an IDX file (gzip if ``compress`` or the name ends in ``.gz``).

    Mostly for tests and for preparing small fixtures.
    """
    path = Path(path)
    arr = np.asarray(array)
    key = arr.dtype.newbyteorder("=")
    if key not in _IDX_CODES:
        raise ValueError(f"dtype {arr.dtype} has no IDX type code")
    code = _IDX_CODES[key]
    header = bytes([0, 0, code, arr.ndim]) + np.asarray(arr.shape, dtype=">u4").tobytes()
    payload = header + np.ascontiguousarray(arr, dtype=_IDX_DTYPES[code]).tobytes()
    if compress is None:
        compress = path.name.endswith(".gz")
    if compress:
        payload = gzip.compress(payload, mtime=0)
    path.write_bytes(payload)
    return path


# ----------------------------------------------------------------------------
# Checksums and download
# ----------------------------------------------------------------------------


def md5sum(path: PathLike, chunk: int = 1 << 20) -> str:
    h = hashlib.md5()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(chunk), b""):
            h.update(block)
    return h.hexdigest()


def verify_md5(path: PathLike, md5: str) -> bool:
    """True if the file exists and its MD5 equals ``md5`` (case-insensitive)."""
    try:
        return md5sum(path) == md5.lower()
    except OSError:
        return False


def _progress_bar(name: str, total: Optional[int]) -> Callable[[int], None]:
    """Return ``update(nbytes)``; ``update(-1)`` closes. tqdm if available."""
    try:
        from tqdm import tqdm
    except ImportError:
        tqdm = None
    if tqdm is not None:
        bar = tqdm(total=total, unit="B", unit_scale=True, desc=name, file=sys.stderr)

        def update_bar(n: int) -> None:
            if n < 0:
                bar.close()
            else:
                bar.update(n)

        return update_bar

    state = {"done": 0, "shown": -1}

    def update(n: int) -> None:
        if n < 0:
            if total and state["shown"] < 100:
                print(f"{name}: 100%", file=sys.stderr, flush=True)
            elif not total:
                print(f"{name}: {state['done']} bytes", file=sys.stderr, flush=True)
            return
        state["done"] += n
        if total:
            pct = min(100, state["done"] * 100 // total)
            step = pct - pct % 10
            if step > state["shown"]:
                state["shown"] = step
                print(f"{name}: {step}%", file=sys.stderr, flush=True)

    return update


def _fetch(url: str, target: Path, md5: Optional[str], progress: bool, timeout: float) -> None:
    """Download ``url`` to a temp file beside ``target``, check MD5, rename atomically."""
    fd, tmp_name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}.", suffix=".part")
    tmp = Path(tmp_name)
    ok = False
    try:
        h = hashlib.md5()
        with os.fdopen(fd, "wb") as out, urllib.request.urlopen(url, timeout=timeout) as resp:
            length = resp.headers.get("Content-Length")
            total = int(length) if length and length.isdigit() else None
            update = _progress_bar(target.name, total) if progress else None
            try:
                for block in iter(lambda: resp.read(1 << 16), b""):
                    out.write(block)
                    h.update(block)
                    if update:
                        update(len(block))
            finally:
                if update:
                    update(-1)
        got = h.hexdigest()
        if md5 is not None and got != md5.lower():
            raise ValueError(f"MD5 mismatch (got {got}, expected {md5.lower()})")
        os.replace(tmp, target)
        ok = True
    finally:
        if not ok:
            tmp.unlink(missing_ok=True)


def download(
    cache_dir: Optional[PathLike] = None,
    mirrors: Sequence[str] = MIRRORS,
    progress: bool = True,
    checksums: Optional[Mapping[str, str]] = None,
    files: Sequence[str] = FILES,
    timeout: float = 30.0,
) -> Path:
    """Download the MNIST files that are missing (or fail their MD5) into ``cache_dir``.

    Each file is fetched from the first mirror that serves it with the right
    MD5 (``checksums`` defaults to :data:`MD5S`; a file absent from the mapping
    is not checked). Files are written to a temp name in ``cache_dir`` and
    renamed into place, so an interrupted download never leaves a partial
    file under the real name. Mirrors may be any URL urllib opens
    (``file://`` included). Returns the cache directory. Raises
    :class:`MNISTError` if some file could not be obtained from any mirror.
    """
    cache = Path(cache_dir).expanduser() if cache_dir is not None else default_cache_dir()
    sums = MD5S if checksums is None else checksums
    if not mirrors:
        raise MNISTError("download: no mirrors given")
    try:
        cache.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise MNISTError(f"cannot create cache dir {cache} ({e.strerror or e}); pass --data-dir") from None
    for name in files:
        target = cache / name
        md5 = sums.get(name)
        if target.is_file() and (md5 is None or verify_md5(target, md5)):
            continue
        errors: List[str] = []
        for mirror in mirrors:
            url = mirror if mirror.endswith("/") else mirror + "/"
            url += name
            try:
                _fetch(url, target, md5, progress, timeout)
                break
            except (OSError, ValueError, http.client.HTTPException) as e:  # URLError is an OSError
                reason = getattr(e, "reason", None) or e
                errors.append(f"{url}: {reason}")
        else:
            raise MNISTError(
                f"could not download {name} into {cache}: " + "; ".join(errors)
                + f" (needs internet; offline, pass --data-dir {OFFLINE_HINT})"
            )
    return cache


_download = download  # ``load`` has a ``download`` flag that shadows the function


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
