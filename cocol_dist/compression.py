"""Compressors: how one flat vector becomes the bytes of a message, and back.

A compressor maps a vector x ∈ ℝᵈ to a uint8 buffer whose size `wire_bytes(d)` is fixed by its settings
and d alone (so a receiver knows how much to receive before anything arrives), and decodes it again:

    buf = c.encode(x, seed)              # uint8, exactly c.wire_bytes(d) bytes
    c.decode_add_(out, buf, weight, seed)  # out += weight · C(x)

`seed` makes the random choices (QSGD's dithering, rand-k's coordinates) reproducible: sender and every
receiver derive it from (channel, stream, round, sender), so rand-k sends no indices and a simulated team
draws exactly what a gloo team draws.

Specs (the `compression=` argument and `--compression`):

    none                 the vector as it is (its own dtype)
    fp16, bf16           a cast to 16 bits
    qsgd:BITS[:BUCKET]   unbiased stochastic quantization, BITS ∈ 2..16 bits per entry on the wire (sign
                         included: s = 2^(BITS−1) − 1 levels per sign), one float32 norm per BUCKET entries
                         (an integer, default 256), per `vector` or per parameter `tensor`
    topk:FRACTION        the largest ⌈FRACTION·d⌉ entries by magnitude: float32 values + their positions
    randk:FRACTION       ⌈FRACTION·d⌉ entries at positions drawn from the shared seed: values only
    sign[:BUCKET]        one bit per entry, scaled by the bucket's mean magnitude (ℓ₁/n)
    paper                the reference code's quantizer (experiment-spec §1.4): s = 65535 levels + a sign
                         (17 bits), one norm per vector for θ-like streams, per tensor for trackers

topk, randk and sign are biased: use them with error feedback (`DecentralizedOptimizer(error_feedback=True)`,
the default for every lossy compressor but `paper`).
"""
from __future__ import annotations

import abc
import dataclasses
import math
from typing import Dict, Mapping, Optional, Sequence, Tuple, Union

import numpy as np
import torch

SPEC_FORMS = ("none", "fp16", "bf16", "qsgd:BITS[:BUCKET|vector|tensor]", "topk:FRACTION", "randk:FRACTION",
              "sign[:BUCKET|vector|tensor]", "paper", "STREAM=SPEC,STREAM=SPEC (per stream)")
DEFAULT_BUCKET = 256
NORM_BYTES = 4   # one float32 per bucket
VALUE_BYTES = 4  # top-k / rand-k values travel as float32


class CompressionError(ValueError):
    """A compression spec or setting that cannot work; the message names the spec and the valid forms."""


# -- bit packing ------------------------------------------------------------------------------------
def pack_bits(codes: torch.Tensor, bits: int) -> torch.Tensor:
    """Pack non-negative integers < 2**bits, `bits` each, little-endian, into ⌈n·bits/8⌉ bytes."""
    c = codes.reshape(-1).to(torch.int64).numpy()
    matrix = ((c[:, None] >> np.arange(bits, dtype=np.int64)) & 1).astype(np.uint8)
    return torch.from_numpy(np.packbits(matrix.reshape(-1), bitorder="little"))


def unpack_bits(buf: torch.Tensor, n: int, bits: int) -> torch.Tensor:
    """Inverse of `pack_bits`: the first n integers of `bits` bits each (int64)."""
    flat = np.unpackbits(buf.contiguous().numpy(), count=n * bits, bitorder="little").reshape(n, bits)
    return torch.from_numpy(flat.astype(np.int64) @ (np.int64(1) << np.arange(bits, dtype=np.int64)))


def packed_bytes(n: int, bits: int) -> int:
    return (n * bits + 7) // 8


def _as_bytes(t: torch.Tensor) -> torch.Tensor:
    return t.contiguous().reshape(-1).view(torch.uint8)


def _from_bytes(buf: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    # a slice of a larger buffer may start at an offset the dtype cannot view: copy it then
    size = torch.empty((), dtype=dtype).element_size()
    if buf.storage_offset() % size:
        buf = buf.clone()
    return buf.view(dtype)


def _generator(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed & 0x7FFF_FFFF_FFFF_FFFF)


# -- the interface ----------------------------------------------------------------------------------
class Compressor(abc.ABC):
    """One message stream's encoding. Subclasses define `spec`, `wire_bytes`, `encode`, `decode`."""

    #: the canonical spec text (what a rank tells its neighbours, and what `parse` reads back)
    spec: str = ""
    #: True when decode(encode(x)) == x exactly
    lossless: bool = False
    #: True when E[C(x)] = x (plain compression without error feedback stays unbiased)
    unbiased: bool = False

    def bind(self, dtype: torch.dtype, tensor_sizes: Sequence[int]) -> "Compressor":
        """A copy set up for vectors of `dtype` made of parameter tensors of `tensor_sizes` entries
        (only the identity and per-tensor buckets care)."""
        return self

    @abc.abstractmethod
    def wire_bytes(self, d: int) -> int:
        """Exact size of `encode(x)` for x of d entries."""

    @abc.abstractmethod
    def encode(self, x: torch.Tensor, seed: int) -> torch.Tensor:
        """x: (d,) finite floats. Returns uint8 of `wire_bytes(d)` entries."""

    @abc.abstractmethod
    def decode(self, buf: torch.Tensor, d: int, seed: int, dtype: torch.dtype) -> torch.Tensor:
        """C(x) as a (d,) tensor of `dtype`, from `encode`'s bytes and the same seed."""

    def variance_bound(self, d: int) -> float:
        """ω with E‖C(x) − x‖² ≤ ω‖x‖² for an unbiased compressor (0 for a lossless one). Error
        feedback applies C/(1 + ω), which is contractive whatever ω (Koloskova et al. 2019)."""
        return 0.0

    def decode_add_(self, out: torch.Tensor, buf: torch.Tensor, weight: float, seed: int) -> torch.Tensor:
        """out += weight · C(x)."""
        return out.add_(self.decode(buf, out.numel(), seed, out.dtype), alpha=weight)

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self.spec!r})"


@dataclasses.dataclass(repr=False)
class Identity(Compressor):
    """The vector's own bytes (float32 models send 4 bytes an entry)."""
    dtype: torch.dtype = torch.float32
    spec = "none"
    lossless = True
    unbiased = True

    def bind(self, dtype, tensor_sizes):
        return dataclasses.replace(self, dtype=dtype)

    def wire_bytes(self, d):
        return d * torch.empty((), dtype=self.dtype).element_size()

    def encode(self, x, seed):
        return _as_bytes(x.to(self.dtype)).clone()

    def decode(self, buf, d, seed, dtype):
        return _from_bytes(buf, self.dtype).to(dtype)


@dataclasses.dataclass(repr=False)
class Cast(Compressor):
    """Round to a 16-bit float (fp16 overflows above 65504: the message is then refused as non-finite)."""
    to: torch.dtype = torch.float16

    @property
    def spec(self):
        return {torch.float16: "fp16", torch.bfloat16: "bf16"}[self.to]

    def wire_bytes(self, d):
        return 2 * d

    def encode(self, x, seed):
        return _as_bytes(x.to(self.to)).clone()

    def decode(self, buf, d, seed, dtype):
        return _from_bytes(buf, self.to).to(dtype)


class _Buckets:
    """Which bucket each entry belongs to: fixed-size chunks, the whole vector, or parameter tensors."""

    def __init__(self, bucket: Union[int, str], tensor_sizes: Sequence[int] = ()):
        self.bucket, self.tensor_sizes = bucket, tuple(tensor_sizes)
        self._ids: Dict[int, Tuple[torch.Tensor, int]] = {}

    def count(self, d: int) -> int:
        return self.ids(d)[1]

    def ids(self, d: int) -> Tuple[torch.Tensor, int]:
        cached = self._ids.get(d)
        if cached is None:
            if self.bucket == "vector":
                ids = torch.zeros(d, dtype=torch.int64)
            elif self.bucket == "tensor":
                sizes = self.tensor_sizes if sum(self.tensor_sizes) == d else (d,)
                ids = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes, dtype=torch.int64))
            else:
                ids = torch.arange(d) // int(self.bucket)
            cached = self._ids[d] = (ids, int(ids[-1]) + 1 if d else 0)
        return cached

    def sums(self, values: torch.Tensor) -> torch.Tensor:
        ids, n = self.ids(values.numel())
        return torch.zeros(n, dtype=values.dtype).index_add_(0, ids, values)

    def spread(self, per_bucket: torch.Tensor, d: int) -> torch.Tensor:
        return per_bucket[self.ids(d)[0]]


def _bucket_text(bucket) -> str:
    return "" if bucket == DEFAULT_BUCKET else f":{bucket}"


class QSGD(Compressor):
    """Unbiased stochastic quantization (Alistarh et al.): per bucket b with norm n = ‖x_b‖₂,
    Q(x)ᵢ = n · sign(xᵢ) · ξᵢ / s with ξᵢ = ⌊s|xᵢ|/n⌋ + Bernoulli(frac), so E[Q(x)] = x.
    Wire: ⌈d·bits/8⌉ bytes of packed levels (ξ·sign + s, in [0, 2s]) + 4 bytes per bucket."""
    unbiased = True

    def __init__(self, bits: int, bucket: Union[int, str] = DEFAULT_BUCKET, levels: Optional[int] = None,
                 tensor_sizes: Sequence[int] = (), name: Optional[str] = None):
        self.bits, self.bucket = bits, bucket
        self.levels = levels if levels is not None else 2 ** (bits - 1) - 1
        if 2 * self.levels >= 2 ** bits:
            raise CompressionError(f"qsgd: {self.levels} levels per sign do not fit {bits} bits")
        self._buckets = _Buckets(bucket, tensor_sizes)
        self.spec = name or f"qsgd:{bits}{_bucket_text(bucket)}"

    def bind(self, dtype, tensor_sizes):
        return QSGD(self.bits, self.bucket, self.levels, tensor_sizes, self.spec)

    def variance_bound(self, d):
        if self.bucket == "vector":
            size = d
        elif self.bucket == "tensor":
            size = max(self._buckets.tensor_sizes) if sum(self._buckets.tensor_sizes) == d else d
        else:
            size = min(int(self.bucket), d)
        s = self.levels
        return min(size / s ** 2, size ** 0.5 / s)  # QSGD's bound (Alistarh et al. 2017, Lemma 3.1)

    def wire_bytes(self, d):
        return packed_bytes(d, self.bits) + NORM_BYTES * self._buckets.count(d)

    def encode(self, x, seed):
        d, s = x.numel(), self.levels
        work = x.to(torch.float64)
        norms = self._buckets.sums(work * work).sqrt().to(torch.float32)
        n = self._buckets.spread(norms.to(torch.float64), d)
        scaled = torch.where(n > 0, s * work.abs() / torch.where(n > 0, n, 1.0), torch.zeros_like(work))
        low = scaled.floor()
        up = torch.rand(d, generator=_generator(seed), dtype=torch.float64) < (scaled - low)
        level = (low + up).clamp_(max=s)
        codes = (torch.sign(work) * level + s).to(torch.int64)
        return torch.cat([_as_bytes(norms), pack_bits(codes, self.bits)])

    def decode(self, buf, d, seed, dtype):
        nb = self._buckets.count(d)
        norms = _from_bytes(buf[:NORM_BYTES * nb], torch.float32).to(torch.float64)
        codes = unpack_bits(buf[NORM_BYTES * nb:], d, self.bits)
        values = self._buckets.spread(norms, d) * (codes - self.levels).to(torch.float64) / self.levels
        return values.to(dtype)


class TopK(Compressor):
    """The k = ⌈f·d⌉ largest entries by magnitude. Positions travel as a d-bit mask or as k packed
    ⌈log₂ d⌉-bit integers, whichever is smaller for this d and k (both sizes are fixed by d and f);
    values as float32 in ascending position order."""

    def __init__(self, fraction: float):
        self.fraction = fraction
        self.spec = f"topk:{fraction:g}"

    def k(self, d: int) -> int:
        return max(1, min(d, math.ceil(self.fraction * d - 1e-9)))

    @staticmethod
    def index_bits(d: int) -> int:
        return max(1, (d - 1).bit_length())

    def _uses_mask(self, d: int) -> bool:
        return d <= self.k(d) * self.index_bits(d)

    def wire_bytes(self, d):
        k = self.k(d)
        positions = packed_bytes(d, 1) if self._uses_mask(d) else packed_bytes(k, self.index_bits(d))
        return VALUE_BYTES * k + positions

    def _positions(self, x: torch.Tensor, seed: int) -> torch.Tensor:
        return torch.topk(x.abs(), self.k(x.numel()), sorted=False).indices.sort().values

    def encode(self, x, seed):
        d = x.numel()
        idx = self._positions(x, seed)
        values = _as_bytes(x[idx].to(torch.float32))
        if self._uses_mask(d):
            mask = torch.zeros(d, dtype=torch.int64)
            mask[idx] = 1
            positions = pack_bits(mask, 1)
        else:
            positions = pack_bits(idx, self.index_bits(d))
        return torch.cat([values, positions])

    def _decode_positions(self, buf, d, seed):
        if self._uses_mask(d):
            return unpack_bits(buf, d, 1).nonzero().reshape(-1)
        return unpack_bits(buf, self.k(d), self.index_bits(d))

    def decode(self, buf, d, seed, dtype):
        k = self.k(d)
        values = _from_bytes(buf[:VALUE_BYTES * k], torch.float32)
        out = torch.zeros(d, dtype=dtype)
        out[self._decode_positions(buf[VALUE_BYTES * k:], d, seed)] = values.to(dtype)
        return out


class RandK(TopK):
    """k = ⌈f·d⌉ entries at positions drawn from the shared seed (unscaled: contractive, for error
    feedback). Only the float32 values travel."""

    def __init__(self, fraction: float):
        super().__init__(fraction)
        self.spec = f"randk:{fraction:g}"

    def wire_bytes(self, d):
        return VALUE_BYTES * self.k(d)

    def _positions(self, x, seed):
        d = x.numel()
        return torch.randperm(d, generator=_generator(seed))[:self.k(d)].sort().values

    def encode(self, x, seed):
        return _as_bytes(x[self._positions(x, seed)].to(torch.float32)).clone()

    def decode(self, buf, d, seed, dtype):
        out = torch.zeros(d, dtype=dtype)
        out[self._positions(out, seed)] = _from_bytes(buf, torch.float32).to(dtype)
        return out


class Sign(Compressor):
    """sign(xᵢ) · mean_b |x| per bucket b (scaled sign, as EF-signSGD): 1 bit an entry + 4 bytes a bucket."""

    def __init__(self, bucket: Union[int, str] = DEFAULT_BUCKET, tensor_sizes: Sequence[int] = ()):
        self.bucket = bucket
        self._buckets = _Buckets(bucket, tensor_sizes)
        self.spec = f"sign{_bucket_text(bucket)}"

    def bind(self, dtype, tensor_sizes):
        return Sign(self.bucket, tensor_sizes)

    def wire_bytes(self, d):
        return packed_bytes(d, 1) + NORM_BYTES * self._buckets.count(d)

    def encode(self, x, seed):
        d = x.numel()
        work = x.to(torch.float64)
        ids, nb = self._buckets.ids(d)
        counts = torch.bincount(ids, minlength=nb).to(torch.float64)
        scale = (self._buckets.sums(work.abs()) / counts).to(torch.float32)
        return torch.cat([_as_bytes(scale), pack_bits((work >= 0).to(torch.int64), 1)])

    def decode(self, buf, d, seed, dtype):
        nb = self._buckets.count(d)
        scale = _from_bytes(buf[:NORM_BYTES * nb], torch.float32).to(torch.float64)
        signs = unpack_bits(buf[NORM_BYTES * nb:], d, 1).to(torch.float64) * 2 - 1
        return (self._buckets.spread(scale, d) * signs).to(dtype)


# -- specs --------------------------------------------------------------------------------------------
#: the reference code's norm granularity per algorithm and stream (experiment-spec §1.4)
PAPER_GRANULARITY = {"cocol": {"theta": "vector", "y": "tensor"}, "dinno": {"theta": "vector"}}
PAPER_LEVELS, PAPER_BITS = 65535, 17


def _bad(spec: str, why: str, flag: str) -> CompressionError:
    return CompressionError(f"{flag} {spec!r}: {why}; valid forms: {', '.join(SPEC_FORMS)}")


def _bucket(text: str, spec: str, flag: str) -> Union[int, str]:
    if text in ("vector", "tensor"):
        return text
    try:
        bucket = int(text)
    except ValueError:
        raise _bad(spec, f"bucket {text!r} is not an integer, 'vector' or 'tensor'", flag) from None
    if bucket < 1:
        raise _bad(spec, f"bucket must be >= 1, got {bucket}", flag)
    return bucket


def _fraction(text: str, spec: str, flag: str) -> float:
    try:
        f = float(text)
    except ValueError:
        raise _bad(spec, f"fraction {text!r} is not a number", flag) from None
    if not 0 < f <= 1:
        raise _bad(spec, f"fraction must be in (0, 1], got {f:g}", flag)
    return f


def parse_one(spec: str, flag: str = "compression") -> Compressor:
    """One compressor from its spec text (see the module docstring)."""
    if not isinstance(spec, str) or not spec.strip():
        raise _bad(str(spec), "empty spec", flag)
    text = spec.strip().lower()
    name, *args = text.split(":")
    if name == "none" and not args:
        return Identity()
    if name in ("fp16", "bf16") and not args:
        return Cast(torch.float16 if name == "fp16" else torch.bfloat16)
    if name == "qsgd" and 1 <= len(args) <= 2:
        try:
            bits = int(args[0])
        except ValueError:
            raise _bad(spec, f"BITS {args[0]!r} is not an integer", flag) from None
        if not 2 <= bits <= 16:
            raise _bad(spec, f"BITS must be in 2..16, got {bits}", flag)
        return QSGD(bits, _bucket(args[1], spec, flag) if len(args) == 2 else DEFAULT_BUCKET)
    if name in ("topk", "randk") and len(args) == 1:
        return (TopK if name == "topk" else RandK)(_fraction(args[0], spec, flag))
    if name == "sign" and len(args) <= 1:
        return Sign(_bucket(args[0], spec, flag) if args else DEFAULT_BUCKET)
    known = {"none", "fp16", "bf16", "qsgd", "topk", "randk", "sign", "paper"}
    why = f"unknown compressor {name!r}" if name not in known else "wrong number of ':' arguments"
    raise _bad(spec, why, flag)


def paper_compressor(algorithm: str, stream: str) -> Compressor:
    granularity = PAPER_GRANULARITY.get(algorithm, {}).get(stream, "tensor")
    return QSGD(PAPER_BITS, granularity, levels=PAPER_LEVELS, name=f"paper:{granularity}")


def check_spec(text: str, flag: str = "--compression") -> str:
    """Validate a spec's form without knowing the algorithm (a command line's type check)."""
    if "=" not in text:
        if text.strip().lower() != "paper":
            parse_one(text, flag)
        return text
    for part in text.split(","):
        key, sep, value = part.partition("=")
        if not sep or not key.strip():
            raise _bad(text, f"{part!r} is not STREAM=SPEC", flag)
        if value.strip().lower() != "paper":
            parse_one(value, flag)
    return text


CompressionSpec = Union[None, str, Compressor, Mapping[str, Union[str, Compressor]]]


def resolve(spec: CompressionSpec, algorithm: str, streams: Sequence[str],
            flag: str = "compression") -> Dict[str, Compressor]:
    """The compressor of every stream of `algorithm`: one spec for all, or a per-stream mapping
    ({"theta": "topk:0.05", "y": "qsgd:8"}, or the text "theta=topk:0.05,y=qsgd:8"); streams left out
    of a mapping are sent uncompressed."""
    if spec is None:
        return {s: Identity() for s in streams}
    if isinstance(spec, Compressor):
        return {s: spec for s in streams}
    if isinstance(spec, str) and "=" not in spec:
        if spec.strip().lower() == "paper":
            return {s: paper_compressor(algorithm, s) for s in streams}
        one = parse_one(spec, flag)
        return {s: one for s in streams}
    if isinstance(spec, str):
        pairs = {}
        for part in spec.split(","):
            key, sep, text = part.partition("=")
            if not sep or not key.strip():
                raise _bad(spec, f"{part!r} is not STREAM=SPEC", flag)
            pairs[key.strip()] = text.strip()
        spec = pairs
    unknown = sorted(set(spec) - set(streams))
    if unknown:
        raise CompressionError(f"{flag}: {algorithm} sends no stream {unknown}; its streams are {list(streams)}")
    out: Dict[str, Compressor] = {}
    for s in streams:
        value = spec.get(s, "none")
        if isinstance(value, Compressor):
            out[s] = value
        elif isinstance(value, str) and value.strip().lower() == "paper":
            out[s] = paper_compressor(algorithm, s)
        else:
            out[s] = parse_one(value, flag)
    return out


__all__ = ["Compressor", "CompressionError", "Identity", "Cast", "QSGD", "TopK", "RandK", "Sign", "parse_one",
           "resolve", "check_spec", "pack_bits", "unpack_bits", "SPEC_FORMS"]
