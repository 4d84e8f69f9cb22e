"""The MNIST files: names, checksums and mirrors, the IDX format (read, validate, write), and the
download into a cache directory (temp file, MD5 check, atomic rename; falls back to the next mirror).
Every problem raises :class:`MNISTError` naming the file, what is wrong and what to do."""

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
from pathlib import Path
from typing import Callable, Dict, List, Mapping, Optional, Sequence, Union

import numpy as np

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
