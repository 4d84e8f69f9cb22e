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

from typing import Dict, Mapping, Sequence, Union

import torch

from .compressors import (DEFAULT_BUCKET, NORM_BYTES, SPEC_FORMS, VALUE_BYTES, QSGD, Cast, CompressionError,
                          Compressor, Identity, RandK, Sign, TopK, pack_bits, packed_bytes, unpack_bits)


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
           "resolve", "check_spec", "pack_bits", "unpack_bits", "packed_bytes", "SPEC_FORMS", "DEFAULT_BUCKET",
           "NORM_BYTES", "VALUE_BYTES", "CompressionSpec", "paper_compressor"]
