"""The compressors themselves: a flat vector to a fixed-size uint8 buffer and back.

Specs, parsing and the per-stream choice live in `cocol_dist.compression`, which re-exports every name
here; see its docstring for what each compressor does on the wire.
"""
from __future__ import annotations

import abc
import dataclasses
import math
from typing import Dict, Optional, Sequence, Tuple, Union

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


__all__ = ["Compressor", "CompressionError", "Identity", "Cast", "QSGD", "TopK", "RandK", "Sign",
           "pack_bits", "unpack_bits", "packed_bytes", "SPEC_FORMS", "DEFAULT_BUCKET"]
