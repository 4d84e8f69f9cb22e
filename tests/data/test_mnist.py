"""MNIST data layer: IDX reader, checksums, download (fake file:// mirrors), load, splits."""

import gzip
import hashlib
from pathlib import Path

import numpy as np
import pytest
import torch

from cocol_dist.data import mnist
from cocol_dist.data.mnist import (
    FILES,
    MD5S,
    TEST_IMAGES,
    TEST_LABELS,
    TRAIN_IMAGES,
    TRAIN_LABELS,
    MNISTError,
    make_split,
    read_idx,
    split_iid,
    split_one_class,
    split_two_classes,
    write_idx,
)

SHARED_MNIST = Path(__file__).resolve().parents[3] / "shared" / "data" / "mnist"
if not SHARED_MNIST.is_dir():
    SHARED_MNIST = Path("/work/shared/data/mnist")

# Training-set class counts of the real MNIST (spec §3.1 node sizes).
MNIST_TRAIN_COUNTS = [5923, 6742, 5958, 6131, 5842, 5421, 5918, 6265, 5851, 5949]


def md5_of(path):
    return hashlib.md5(Path(path).read_bytes()).hexdigest()


def synthetic(n, seed):
    """n images (uint8 n x 28 x 28) and labels with every class present."""
    rng = np.random.default_rng(seed)
    labels = np.concatenate([np.arange(10), rng.integers(0, 10, n - 10)]).astype(np.uint8)
    rng.shuffle(labels)
    images = rng.integers(0, 256, (n, 28, 28), dtype=np.uint8)
    images[:, 0, 0] = labels  # lets tests check that images and labels stay paired
    return images, labels


def write_set(d, prefix, n, seed):
    images, labels = synthetic(n, seed)
    write_idx(Path(d) / f"{prefix}-images-idx3-ubyte.gz", images)
    write_idx(Path(d) / f"{prefix}-labels-idx1-ubyte.gz", labels)
    return images, labels


def sums_of(d):
    return {name: md5_of(Path(d) / name) for name in FILES if (Path(d) / name).exists()}


# --------------------------------------------------------------------- IDX


@pytest.mark.parametrize("name", ["x-idx3-ubyte.gz", "x-idx3-ubyte"])
def test_idx_round_trip(tmp_path, name):
    images, _ = synthetic(30, 1)
    p = write_idx(tmp_path / name, images)
    assert (p.read_bytes()[:2] == b"\x1f\x8b") == name.endswith(".gz")
    out = read_idx(p)
    assert out.dtype == np.uint8 and out.shape == (30, 28, 28)
    np.testing.assert_array_equal(out, images)
    out[0, 0, 0] = 7  # writable copy


def test_idx_raw_header_bytes_and_other_dtypes(tmp_path):
    labels = np.array([3, 1, 4], dtype=np.uint8)
    p = write_idx(tmp_path / "l-idx1-ubyte", labels)
    assert p.read_bytes() == bytes([0, 0, 8, 1, 0, 0, 0, 3, 3, 1, 4])
    f = np.arange(6, dtype=np.float32).reshape(2, 3)
    np.testing.assert_array_equal(read_idx(write_idx(tmp_path / "f.gz", f)), f)


def _raw(dims, payload_len, code=8, magic=b"\x00\x00"):
    hdr = magic + bytes([code, len(dims)]) + np.asarray(dims, dtype=">u4").tobytes()
    return hdr + bytes(payload_len)


@pytest.mark.parametrize(
    "content, name, needle",
    [
        (gzip.compress(_raw([2, 3], 6, magic=b"\x08\x03")), "b-idx2-ubyte.gz", "magic"),
        (gzip.compress(_raw([4, 28, 28], 3 * 784)), "b-idx3-ubyte.gz", "truncated"),
        (_raw([4, 28, 28], 3 * 784), "b-idx3-ubyte", "truncated"),
        (_raw([2, 28, 28], 3 * 784), "b-idx3-ubyte", "wrong dims"),
        (_raw([2], 2, code=0x42), "b-idx1-ubyte", "type"),
        (b"\x00\x00", "b-idx1-ubyte", "too short"),
        (_raw([1], 1), "b-idx1-ubyte.gz", "not a gzip"),  # named .gz but raw content
        (b"\x1f\x8bthis is not deflate data", "b-idx1-ubyte.gz", "gzip"),
        (gzip.compress(_raw([100], 100))[:-12], "b-idx1-ubyte.gz", "gzip"),  # cut gzip stream
    ],
    ids=["bad-magic", "truncated-gz", "truncated-raw", "wrong-dims", "bad-type", "short",
         "not-gzip", "bad-gzip", "truncated-gzip"],
)
def test_idx_corrupt(tmp_path, content, name, needle):
    p = tmp_path / name
    p.write_bytes(content)
    with pytest.raises(MNISTError) as ei:
        read_idx(p)
    msg = str(ei.value)
    assert str(p) in msg and needle in msg
    # a file of the user's own: replace it; nothing to delete, and --download would not help
    assert "replace it with an intact copy" in msg and "delete" not in msg and "--download" not in msg
    assert "\n" not in msg


def test_md5_table_and_verify(tmp_path):
    assert MD5S[TEST_IMAGES] == "9fb629c4189551a2d022fa330f9573f3"
    assert MD5S[TEST_LABELS] == "ec29112dd5afa0611ce80d1b7f02629c"
    assert MD5S[TRAIN_IMAGES] == "f68b3c2dcbeaaa9fbdd348bbdeb94873"
    assert MD5S[TRAIN_LABELS] == "d53e105ee54ea40749a09fcbcd1e9432"
    p = tmp_path / "f"
    p.write_bytes(b"abc")
    assert mnist.verify_md5(p, "900150983CD24FB0D6963F7D28E17F72")
    assert not mnist.verify_md5(p, "0" * 32)
    assert not mnist.verify_md5(tmp_path / "missing", "0" * 32)


# -------------------------------------------------------------------- load


def test_load_offline_stratified(tmp_path):
    _, labels = write_set(tmp_path, "t10k", 200, 2)
    sums = sums_of(tmp_path)
    d = mnist.load(tmp_path, checksums=sums, val_fraction=0.25, seed=3)
    assert not d.full and d.data_dir == tmp_path
    assert "offline" in d.source and str(tmp_path) in d.source and "seed 3" in d.source
    assert f"{d.n_train} train / {d.n_val} validation" in d.source
    assert d.n_train + d.n_val == 200 and d.n_val == 50
    assert d.train_images.dtype == torch.uint8 and d.train_images.shape == (150, 28, 28)
    assert d.train_labels.dtype == torch.int64 and d.val_labels.dtype == torch.int64
    # images still paired with their labels
    assert torch.equal(d.train_images[:, 0, 0].long(), d.train_labels)
    assert torch.equal(d.val_images[:, 0, 0].long(), d.val_labels)
    # per class: validation share is 25% up to one image; all classes on both sides
    counts = np.bincount(labels, minlength=10)
    val_c = np.bincount(d.val_labels.numpy(), minlength=10)
    tr_c = np.bincount(d.train_labels.numpy(), minlength=10)
    np.testing.assert_array_equal(val_c + tr_c, counts)
    assert np.all(np.abs(val_c - counts * 0.25) < 1)
    # deterministic by seed, different for another seed
    again = mnist.load(tmp_path, checksums=sums, val_fraction=0.25, seed=3)
    assert torch.equal(again.val_images, d.val_images)
    other = mnist.load(tmp_path, checksums=sums, val_fraction=0.25, seed=4)
    assert not torch.equal(other.val_images, d.val_images)


def test_stratified_split_total_and_disjoint():
    labels = np.repeat(np.arange(10), [980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009])
    tr, va = mnist.stratified_split(labels, 1 / 6, seed=0)
    assert len(va) == 1667 and len(tr) == 8333
    assert np.intersect1d(tr, va).size == 0
    np.testing.assert_array_equal(np.sort(np.concatenate([tr, va])), np.arange(10000))
    with pytest.raises(ValueError):
        mnist.stratified_split(labels, 1.0)


def test_load_full(tmp_path):
    tr_x, tr_y = write_set(tmp_path, "train", 120, 5)
    te_x, te_y = write_set(tmp_path, "t10k", 40, 6)
    d = mnist.load(tmp_path, checksums=sums_of(tmp_path))
    assert d.full
    assert d.source == "full MNIST: 120 train / 40 test (validation = official test set)"
    np.testing.assert_array_equal(d.train_images.numpy(), tr_x)
    np.testing.assert_array_equal(d.val_labels.numpy(), te_y)


def test_load_md5_mismatch_and_skip(tmp_path):
    write_set(tmp_path, "t10k", 50, 7)
    with pytest.raises(MNISTError) as ei:  # default table: synthetic files are readable, but not the official ones
        mnist.load(tmp_path)
    msg = str(ei.value)
    assert f"{tmp_path / TEST_IMAGES}: readable, but its MD5 {md5_of(tmp_path / TEST_IMAGES)} is not the official " \
           f"file's {MD5S[TEST_IMAGES]}" in msg
    assert f"replace it with an intact copy (the official {TEST_IMAGES}: {mnist.MIRRORS[0]}{TEST_IMAGES})" in msg
    assert mnist.load(tmp_path, checksums={}).n_train + 0 > 0  # {} skips the checks


def test_load_uncompressed_files(tmp_path):
    images, labels = synthetic(30, 8)
    write_idx(tmp_path / "t10k-images-idx3-ubyte", images)
    write_idx(tmp_path / "t10k-labels-idx1-ubyte", labels)
    d = mnist.load(tmp_path, val_fraction=0.5)
    assert not d.full and d.n_train + d.n_val == 30


def test_load_mismatched_counts(tmp_path):
    images, labels = synthetic(30, 9)
    write_idx(tmp_path / TEST_IMAGES, images)
    write_idx(tmp_path / TEST_LABELS, labels[:20])
    with pytest.raises(MNISTError, match="20 labels but 30 images"):
        mnist.load(tmp_path, checksums={})


def test_load_missing(tmp_path, monkeypatch):
    with pytest.raises(MNISTError) as ei:
        mnist.load(tmp_path / "empty")
    msg = str(ei.value)
    # a folder of the user's: --download would fill the cache, not this folder
    assert f"no MNIST files in {tmp_path / 'empty'} (no such directory)" in msg and "--download" not in msg
    assert "point --data-dir at the directory that holds them" in msg and "shared/data/mnist" in msg
    # train files alone are not enough either
    write_set(tmp_path, "train", 20, 1)
    with pytest.raises(MNISTError, match="found only"):
        mnist.load(tmp_path, checksums={})
    # default dir comes from $COCOL_DIST_DATA
    monkeypatch.setenv("COCOL_DIST_DATA", str(tmp_path / "env"))
    assert mnist.default_cache_dir() == tmp_path / "env"
    with pytest.raises(MNISTError, match=r"env.*pass --download \(needs internet\) or --data-dir"):
        mnist.load()  # the download cache: there, --download is what fills it
    monkeypatch.delenv("COCOL_DIST_DATA")
    assert mnist.default_cache_dir() == Path.home() / ".cache" / "cocol_dist" / "mnist"


def test_normalize():
    x = torch.tensor([[[0, 255]]], dtype=torch.uint8).expand(2, 28, 2).contiguous()
    y = mnist.normalize(x)
    assert y.shape == (2, 1, 28, 2) and y.dtype == torch.float32
    assert torch.allclose(y[0, 0, 0], torch.tensor([-0.1307 / 0.3081, (1 - 0.1307) / 0.3081]))
    assert mnist.normalize(x, dtype=torch.float64).dtype == torch.float64
    assert mnist.normalize(x.unsqueeze(1)).shape == (2, 1, 28, 2)


# ---------------------------------------------------------------- download


@pytest.fixture
def mirrors(tmp_path):
    """Two fake mirrors: m1 serves a corrupted train-images, m2 serves everything right."""
    m1, m2 = tmp_path / "m1", tmp_path / "m2"
    m1.mkdir()
    m2.mkdir()
    write_set(m2, "train", 60, 10)
    write_set(m2, "t10k", 30, 11)
    sums = sums_of(m2)
    for name in FILES:
        (m1 / name).write_bytes((m2 / name).read_bytes())
    (m1 / TRAIN_IMAGES).write_bytes(b"\x1f\x8b garbage")
    return m1.as_uri() + "/", m2.as_uri(), sums  # second without trailing slash on purpose


def test_download_fallback_and_checksum(tmp_path, mirrors, capsys):
    m1, m2, sums = mirrors
    cache = tmp_path / "cache" / "mnist"
    assert mnist.download(cache, mirrors=[m1, m2], progress=True, checksums=sums) == cache
    for name in FILES:
        assert md5_of(cache / name) == sums[name]
    assert sorted(p.name for p in cache.iterdir()) == sorted(FILES)  # no .part left over
    assert "100%" in capsys.readouterr().err
    d = mnist.load(cache, checksums=sums)
    assert d.full and d.n_train == 60 and d.n_val == 30

    # present and correct -> nothing fetched (no mirrors reachable)
    mnist.download(cache, mirrors=["file:///nonexistent/"], progress=False, checksums=sums)
    # corrupt local copy -> re-downloaded
    (cache / TEST_LABELS).write_bytes(b"junk")
    mnist.download(cache, mirrors=[m2], progress=False, checksums=sums)
    assert md5_of(cache / TEST_LABELS) == sums[TEST_LABELS]


def test_download_all_mirrors_fail(tmp_path, mirrors):
    m1, m2, sums = mirrors
    bad = dict(sums, **{TEST_IMAGES: "0" * 32})
    cache = tmp_path / "c"
    with pytest.raises(MNISTError) as ei:
        mnist.download(cache, mirrors=[m1, m2], progress=False, checksums=bad)
    msg = str(ei.value)
    assert TEST_IMAGES in msg and "MD5 mismatch" in msg and msg.count("file://") == 2
    assert not (cache / TEST_IMAGES).exists()
    assert not any(p.name.endswith(".part") for p in cache.iterdir())
    with pytest.raises(MNISTError, match="could not download"):
        mnist.download(tmp_path / "c2", mirrors=[(tmp_path / "nowhere").as_uri()], progress=False)


def test_load_with_download(tmp_path, mirrors):
    m1, m2, sums = mirrors
    cache = tmp_path / "dl"
    d = mnist.load(cache, download=True, mirrors=[m1, m2], checksums=sums, progress=False)
    assert d.full and d.n_train == 60


# ------------------------------------------------------------------ splits


def mnist_like_labels():
    return np.repeat(np.arange(10), MNIST_TRAIN_COUNTS).astype(np.int64)[
        np.random.default_rng(0).permutation(sum(MNIST_TRAIN_COUNTS))
    ]


def classes_of(labels, parts):
    return [set(np.unique(labels[p]).tolist()) for p in parts]


def assert_partition(parts, n):
    allidx = np.concatenate(parts)
    assert len(allidx) == n and len(np.unique(allidx)) == n  # disjoint and covering
    assert all(p.dtype == np.int64 and np.all(np.diff(p) > 0) for p in parts)


def test_split_one_class():
    y = mnist_like_labels()
    parts = split_one_class(y, 10)
    assert classes_of(y, parts) == [{i} for i in range(10)]
    assert [len(p) for p in parts] == MNIST_TRAIN_COUNTS  # spec §3.1 node sizes
    assert_partition(parts, len(y))
    assert classes_of(y, split_one_class(torch.from_numpy(y), 5)) == [
        {2 * i, 2 * i + 1} for i in range(5)
    ]
    assert classes_of(y, split_one_class(y, 2)) == [set(range(5)), set(range(5, 10))]
    assert len(split_one_class(y, 1)[0]) == len(y)
    for n in (3, 4, 20, 0):
        with pytest.raises(ValueError, match="dividing 10.*two-classes"):
            split_one_class(y, n)


def test_split_two_classes():
    y = mnist_like_labels()
    for n in (20, 50, 100):
        parts = split_two_classes(y, n)
        assert_partition(parts, len(y))
        assert {len(p) for p in parts} == {60000 // n}
        assert all(1 <= len(c) <= 2 for c in classes_of(y, parts))
    # spec §3.6: N = 10 chunk 6 holds three classes (faithful contiguous chunks)
    parts = split_two_classes(y, 10)
    counts = [dict(zip(*np.unique(y[p], return_counts=True))) for p in parts]
    assert counts[0] == {0: 5923, 1: 77} and counts[1] == {1: 6000}
    assert counts[6] == {5: 17, 6: 5918, 7: 65}
    # remainders: array_split semantics, sizes equal +-1, first chunks larger
    small = np.array([3, 0, 1, 2, 0, 1, 1, 3, 2, 0, 0])
    parts = split_two_classes(small, 4)
    assert [len(p) for p in parts] == [3, 3, 3, 2]
    assert_partition(parts, len(small))
    assert [len(p) for p in split_two_classes(y[:1003], 50)] == [21] * 3 + [20] * 47
    with pytest.raises(ValueError):
        split_two_classes(small, 12)


def test_split_iid():
    y = mnist_like_labels()[:1003]
    parts = split_iid(y, 7, seed=1)
    assert_partition(parts, len(y))
    assert max(map(len, parts)) - min(map(len, parts)) <= 1
    assert all(np.array_equal(a, b) for a, b in zip(parts, split_iid(y, 7, seed=1)))
    assert not all(np.array_equal(a, b) for a, b in zip(parts, split_iid(y, 7, seed=2)))
    assert all(len(c) == 10 for c in classes_of(y, parts))


def test_make_split():
    y = mnist_like_labels()[:500]
    assert set(mnist.SPLITS) == {"one-class", "two-classes", "iid"}
    for name in mnist.SPLITS:
        a, b = make_split(name, y, 5, seed=3), make_split(name, y, 5, seed=3)
        assert len(a) == 5 and all(np.array_equal(p, q) for p, q in zip(a, b))
        assert_partition(a, len(y))
    assert all(np.array_equal(p, q) for p, q in zip(make_split("iid", y, 5, 3), split_iid(y, 5, 3)))
    with pytest.raises(ValueError, match="unknown split"):
        make_split("dirichlet", y, 5)


# -------------------------------------------------------- real offline data


@pytest.mark.skipif(
    not (SHARED_MNIST / TEST_IMAGES).is_file(), reason=f"no offline MNIST test set at {SHARED_MNIST}"
)
def test_real_offline_test_set():
    for name in (TEST_IMAGES, TEST_LABELS):
        assert mnist.verify_md5(SHARED_MNIST / name, MD5S[name])
    d = mnist.load(SHARED_MNIST)  # checks the published MD5s
    assert not d.full
    assert d.n_train == 8333 and d.n_val == 1667
    assert d.source == (
        f"offline: only the 10k test set was found in {SHARED_MNIST}; seeded stratified split "
        "8333 train / 1667 validation (seed 0)"
    )
    y = torch.cat([d.train_labels, d.val_labels])
    assert set(y.unique().tolist()) == set(range(10))
    counts = np.bincount(y.numpy(), minlength=10)
    assert counts.tolist() == [980, 1135, 1032, 1010, 982, 892, 958, 1028, 974, 1009]
    val_c = np.bincount(d.val_labels.numpy(), minlength=10)
    assert np.all(np.abs(val_c - counts / 6) < 1)
    x = mnist.normalize(d.val_images)
    assert x.shape == (1667, 1, 28, 28) and abs(float(x.mean())) < 0.1


def test_mnist_labels_out_of_range_are_reported_with_the_file(tmp_path):
    mnist.write_idx(tmp_path / "t10k-images-idx3-ubyte", np.zeros((3, 28, 28), np.uint8), compress=False)
    mnist.write_idx(tmp_path / "t10k-labels-idx1-ubyte", np.array([1, 12, 3], np.uint8), compress=False)
    with pytest.raises(mnist.MNISTError, match=r"t10k-labels-idx1-ubyte.*label 12 out of range 0\.\.9"):
        mnist.load(tmp_path)


# ------------------------------------------------ what a bad file's message tells the user to do


def _truncated_test_set(d):
    images, labels = synthetic(40, 11)
    write_idx(Path(d) / TEST_IMAGES, images)
    write_idx(Path(d) / TEST_LABELS, labels)
    whole = (Path(d) / TEST_IMAGES).read_bytes()
    (Path(d) / TEST_IMAGES).write_bytes(whole[: len(whole) // 2])  # an interrupted copy
    return Path(d) / TEST_IMAGES


def test_a_damaged_file_in_the_users_folder_is_named_with_what_to_do(tmp_path):
    bad = _truncated_test_set(tmp_path)
    with pytest.raises(MNISTError) as ei:
        mnist.load(tmp_path)
    msg = str(ei.value)
    assert msg.startswith(f"{bad}: corrupt or truncated gzip data (")
    assert "an interrupted download or copy?" in msg  # what is wrong, not just a checksum
    assert f"replace it with an intact copy (the official {TEST_IMAGES}: {mnist.MIRRORS[0]}{TEST_IMAGES})" in msg
    assert "delete" not in msg and "--download" not in msg and "\n" not in msg


def test_a_damaged_file_in_the_download_cache_may_be_deleted_and_fetched_again(tmp_path, monkeypatch):
    cache = tmp_path / "cache"
    cache.mkdir()
    monkeypatch.setenv("COCOL_DIST_DATA", str(cache))
    bad = _truncated_test_set(cache)
    with pytest.raises(MNISTError) as ei:
        mnist.load()
    msg = str(ei.value)
    assert f"delete {bad} and run again online: it is downloaded afresh (checksum verified)" in msg
    assert "offline, pass --data-dir DIR holding intact copies" in msg
    assert "delete the cache dir" not in msg and f"delete {cache};" not in msg  # the file, not the folder


def test_mnist_images_of_the_wrong_shape_are_named_with_the_file(tmp_path):
    mnist.write_idx(tmp_path / "t10k-images-idx3-ubyte", np.zeros((3, 28, 27), np.uint8), compress=False)
    mnist.write_idx(tmp_path / "t10k-labels-idx1-ubyte", np.array([1, 2, 3], np.uint8), compress=False)
    with pytest.raises(MNISTError, match=r"t10k-images-idx3-ubyte: expected uint8 Nx28x28 images, got uint8 "
                                         r"\(3, 28, 27\); replace it with an intact copy"):
        mnist.load(tmp_path)
    mnist.write_idx(tmp_path / "t10k-images-idx3-ubyte", np.zeros((3, 28, 28), np.float32), compress=False)
    with pytest.raises(MNISTError, match=r"expected uint8 Nx28x28 images, got float32 \(3, 28, 28\)"):
        mnist.load(tmp_path)
