"""Compressors: exact wire sizes, round trips, QSGD's unbiasedness, bit packing, bad specs, NaN/Inf."""
import math

import pytest
import torch

from cocol_dist import compression as comp

SPECS = ["none", "fp16", "bf16", "qsgd:2", "qsgd:3", "qsgd:8", "qsgd:16", "qsgd:8:vector", "qsgd:8:tensor",
         "qsgd:5:33", "topk:0.01", "topk:0.5", "topk:1", "randk:0.1", "sign", "sign:tensor", "sign:7"]
SIZES = [1, 7, 100, 1001]


def _bound(spec, d):
    return comp.parse_one(spec).bind(torch.float32, (d // 2, d - d // 2) if d > 1 else (d,))


@pytest.mark.parametrize("spec", SPECS)
@pytest.mark.parametrize("d", SIZES)
def test_encoded_size_is_exactly_wire_bytes_and_decode_is_deterministic(spec, d):
    c = _bound(spec, d)
    x = torch.randn(d, generator=torch.Generator().manual_seed(d))
    buf = c.encode(x, seed=3)
    assert buf.dtype == torch.uint8 and buf.numel() == c.wire_bytes(d)
    a, b = c.decode(buf, d, 3, torch.float32), c.decode(buf.clone(), d, 3, torch.float32)
    assert a.shape == (d,) and torch.equal(a, b)
    assert torch.equal(c.encode(x, seed=3), buf)  # the same seed draws the same message


def test_wire_sizes_follow_the_formulas():
    d = 28440  # the MNIST CNN
    assert comp.parse_one("none").wire_bytes(d) == 4 * d
    assert comp.parse_one("fp16").wire_bytes(d) == 2 * d
    assert comp.parse_one("qsgd:8").wire_bytes(d) == d + 4 * math.ceil(d / 256)
    assert comp.parse_one("qsgd:3:vector").wire_bytes(d) == math.ceil(3 * d / 8) + 4
    assert comp.parse_one("sign").wire_bytes(d) == math.ceil(d / 8) + 4 * math.ceil(d / 256)
    # top-k: positions as 15-bit integers (k·15 < d) at 1 %, as a d-bit mask (d < k·15) at 10 %
    k = math.ceil(0.01 * d)
    assert comp.parse_one("topk:0.01").wire_bytes(d) == 4 * k + math.ceil(15 * k / 8)
    assert comp.parse_one("topk:0.1").wire_bytes(d) == 4 * math.ceil(0.1 * d) + math.ceil(d / 8)
    assert comp.parse_one("randk:0.1").wire_bytes(d) == 4 * math.ceil(0.1 * d)  # no positions sent
    paper = comp.resolve("paper", "cocol", ("theta", "y"))
    assert paper["theta"].wire_bytes(d) == math.ceil(17 * d / 8) + 4  # 65535 levels + sign, one norm
    assert paper["theta"].levels == 65535


@pytest.mark.parametrize("spec", ["none", "topk:1"])
def test_lossless_settings_round_trip_exactly(spec):
    x = torch.randn(513)
    c = _bound(spec, 513)
    assert torch.equal(c.decode(c.encode(x, 0), 513, 0, torch.float32), x)


def test_topk_keeps_the_largest_entries_and_randk_follows_the_seed():
    x = torch.tensor([0.1, -5.0, 0.2, 3.0, -0.3, 0.0, 4.0])
    c = comp.parse_one("topk:0.4")  # k = 3
    y = c.decode(c.encode(x, 0), 7, 0, torch.float32)
    assert torch.equal(y, torch.tensor([0.0, -5.0, 0.0, 3.0, 0.0, 0.0, 4.0]))
    r = comp.parse_one("randk:0.4")
    a = r.decode(r.encode(x, 11), 7, 11, torch.float32)
    assert (a != 0).sum() <= 3 and torch.equal(a[a != 0], x[a != 0])
    assert not torch.equal(r._positions(x, 11), r._positions(x, 12))


def test_casts_round_to_sixteen_bits():
    x = torch.tensor([1.0 + 2 ** -12, 3.0e4, -1e-3])
    for spec, dtype in (("fp16", torch.float16), ("bf16", torch.bfloat16)):
        c = comp.parse_one(spec)
        assert torch.equal(c.decode(c.encode(x, 0), 3, 0, torch.float32), x.to(dtype).float())


@pytest.mark.parametrize("spec", ["qsgd:2", "qsgd:4:vector", "qsgd:3:tensor"])
def test_qsgd_is_unbiased(spec):
    d, draws = 300, 3000
    x = torch.randn(d, generator=torch.Generator().manual_seed(1), dtype=torch.float64)
    c = comp.parse_one(spec).bind(torch.float64, (100, 200))
    mean = sum(c.decode(c.encode(x, s), d, s, torch.float64) for s in range(draws)) / draws
    one = c.decode(c.encode(x, 0), d, 0, torch.float64)
    single_error = (one - x).norm()
    assert single_error > 0.05 * x.norm()          # one draw is coarse...
    assert (mean - x).norm() < 4 * single_error / draws ** 0.5  # ...the mean converges at 1/√draws


def test_qsgd_levels_are_signed_and_bounded():
    x = torch.tensor([-1.0, 0.0, 1.0, 0.5])
    c = comp.parse_one("qsgd:2:vector")  # s = 1: ternary, each entry in {-n, 0, n}
    y = c.decode(c.encode(x, 5), 4, 5, torch.float32)
    n = x.norm()
    assert set(torch.round(y / n).tolist()) <= {-1.0, 0.0, 1.0}
    assert y[1] == 0.0
    assert torch.equal(torch.zeros(4), c.decode(c.encode(torch.zeros(4), 0), 4, 0, torch.float32))


def test_sign_scales_each_bucket_by_its_mean_magnitude():
    x = torch.tensor([1.0, -3.0, 2.0, -2.0])
    c = comp.parse_one("sign:2")
    assert torch.equal(c.decode(c.encode(x, 0), 4, 0, torch.float32), torch.tensor([2.0, -2.0, 2.0, -2.0]))


@pytest.mark.parametrize("bits", [1, 2, 3, 5, 7, 8, 13, 16, 17])
@pytest.mark.parametrize("n", [1, 3, 8, 9, 101])
def test_bit_packing_round_trips_at_odd_lengths(bits, n):
    codes = torch.randint(0, 2 ** bits, (n,), generator=torch.Generator().manual_seed(n * bits))
    packed = comp.pack_bits(codes, bits)
    assert packed.numel() == math.ceil(n * bits / 8)
    assert torch.equal(comp.unpack_bits(packed, n, bits), codes)


@pytest.mark.parametrize("spec,text", [
    ("qsgd:0", "BITS must be in 2..16"), ("qsgd:17", "BITS must be in 2..16"), ("qsgd:x", "not an integer"),
    ("topk:1.5", r"fraction must be in \(0, 1\]"), ("topk:0", r"fraction must be in \(0, 1\]"),
    ("randk:abc", "not a number"), ("gzip", "unknown compressor 'gzip'"), ("qsgd:8:0", "bucket must be >= 1"),
    ("sign:big", "bucket 'big'"), ("fp16:2", "wrong number"), ("", "empty spec")])
def test_bad_specs_name_the_flag_and_the_valid_forms(spec, text):
    with pytest.raises(comp.CompressionError, match=text) as info:
        comp.check_spec(spec) if spec else comp.parse_one(spec)
    assert "valid forms" in str(info.value) and "qsgd:BITS" in str(info.value)


def test_per_stream_mappings_and_unknown_streams():
    got = comp.resolve("theta=topk:0.1,y=qsgd:8", "cocol", ("theta", "y"))
    assert got["theta"].spec == "topk:0.1" and got["y"].spec == "qsgd:8"
    assert comp.resolve({"y": "fp16"}, "cocol", ("theta", "y"))["theta"].lossless  # left out: uncompressed
    with pytest.raises(comp.CompressionError, match=r"dinno sends no stream \['y'\]; its streams are \['theta'\]"):
        comp.resolve("y=fp16", "dinno", ("theta",))
    with pytest.raises(comp.CompressionError, match="is not STREAM=SPEC"):
        comp.check_spec("theta=fp16,qsgd:8")
