"""From a robot's vectors to the payload of one message and back, with error feedback.

One `MessageCodec` serves one kind of exchange of one optimizer (a fixed tuple of named streams, e.g.
CoCoL's ("theta", "y")). It is the same object on both backends: a gloo process holds one robot
(R = 1), the simulated network all N (R = N), and every tensor carries that leading robots dimension.

Without error feedback a stream's message is C(x) and receivers mix C(x_j) in place of x_j (a robot
always uses its own x exactly, as the reference code does).

With error feedback (CHOCO-SGD; BEER for the trackers) every robot i keeps a public copy x̂ᵢ of each
stream that it and its neighbours update identically:

    qᵢ = C(xᵢ − x̂ᵢ)            (the only thing sent; an unbiased C of variance ω counts 1/(1 + ω) of it)
    x̂ᵢ ← x̂ᵢ + qᵢ              (on the sender, and on every neighbour from the received bytes)

and a received x_j is replaced by xᵢ + γ (x̂ⱼ − x̂ᵢ), so that

    Σⱼ wᵢⱼ xⱼ   becomes   xᵢ + γ Σⱼ wᵢⱼ (x̂ⱼ − x̂ᵢ)        (mix)
    Σ_{j∈Nᵢ} xⱼ  becomes   |Nᵢ| xᵢ + γ Σ_{j∈Nᵢ} (x̂ⱼ − x̂ᵢ)   (neighbour sum)

Both keep every team-wide sum the algorithms rely on (Σᵢ of the mixed vectors equals Σᵢ xᵢ for a doubly
stochastic W), so gradient tracking still tracks; at a fixed point x̂ = x and the mixing is the lazy
(1 − γ) I + γ W: the exact solution is a fixed point. With C = identity and γ = 1 it is plain mixing.

Time-varying graphs: a neighbour's copy x̂ⱼ is only current if it received every update of j. Every
rank knows whether a link also existed at this stream's previous exchange (the graph is a function of
the round); a link that did not gets a *resync* message instead, j's whole public copy after this
round's update, uncompressed. On a static graph that never happens after the first exchange, where
every copy is 0 on both sides.
"""
from __future__ import annotations

import hashlib
import zlib
from typing import Dict, List, Optional, Sequence, Set, Tuple

import torch

from . import compression
from .compression import Compressor

ALIGN = 8  # each stream's bytes start at a multiple of 8, so float views of the payload stay aligned


def aligned(n: int) -> int:
    return (n + ALIGN - 1) // ALIGN * ALIGN


def stream_seed(base: int, names: Sequence[str], stream: str, round: int, sender: int) -> int:
    """The seed of one stream's compression in one round, the same on the sender and every receiver
    (and the same in a simulated team, whatever else the process has built)."""
    text = f"{base}|{','.join(names)}|{stream}|{round}|{sender}".encode()
    return int.from_bytes(hashlib.blake2b(text, digest_size=8).digest(), "little") & 0x7FFF_FFFF_FFFF_FFFF


class NonFiniteMessage(FloatingPointError):
    """A vector to be sent holds NaN or Inf (or overflows its 16-bit cast)."""


class MessageCodec:
    """Encodes the streams `names` of R local robots (global ranks `ranks`) and decodes neighbours'."""

    def __init__(self, names: Sequence[str], compressors: Dict[str, Compressor], d: int, dtype: torch.dtype,
                 ranks: Sequence[int], error_feedback: bool = False, consensus_step: float = 1.0,
                 seed: int = 0, settings: str = ""):
        self.names = tuple(names)
        self.compressors = [compressors[n] for n in self.names]
        self.d, self.dtype, self.ranks = d, dtype, tuple(ranks)
        self.error_feedback, self.gamma, self.seed = bool(error_feedback), float(consensus_step), seed
        self.settings = settings or " ".join(f"{n}={c.spec}" for n, c in zip(self.names, self.compressors))
        self.kind = zlib.crc32(",".join(self.names).encode())
        self.plain = not self.error_feedback and all(c.lossless for c in self.compressors)
        self.item = torch.empty((), dtype=dtype).element_size()
        self._sizes = [aligned(c.wire_bytes(d)) for c in self.compressors]
        # error feedback needs a contractive C: an unbiased compressor of variance ω is scaled by 1/(1 + ω)
        self._ef_scale = [1.0 / (1.0 + c.variance_bound(d)) for c in self.compressors]
        self._resync_size = aligned(d * self.item)
        # error-feedback state: own public copies (R, d) per stream; neighbours' copies (gloo) by rank
        self.public: Optional[List[torch.Tensor]] = None
        self.copies: Dict[int, List[torch.Tensor]] = {}
        self.exchanges = 0
        self.prev_peers: Dict[int, Set[int]] = {r: set() for r in self.ranks}
        self._last_decoded: Optional[List[List[torch.Tensor]]] = None

    # -- sizes ---------------------------------------------------------------------------------------
    def payload_bytes(self, resync: bool = False) -> int:
        return self._resync_size * len(self.names) if resync else sum(self._sizes)

    def raw_bytes(self) -> int:
        """What the message would be uncompressed: d entries of the model's dtype per stream."""
        return self.d * self.item * len(self.names)

    def is_resync(self, sender: int, receiver: int) -> bool:
        """True when the link sender–receiver needs a full public copy this exchange (both ends agree)."""
        return self.error_feedback and self.exchanges > 0 and receiver not in self.prev_peers[sender]

    # -- encoding ------------------------------------------------------------------------------------
    def _check_finite(self, vectors: Sequence[torch.Tensor]) -> int:
        mask = 0
        for k, v in enumerate(vectors):
            if not bool(torch.isfinite(v).all()):
                mask |= 1 << k
        return mask

    def encode(self, vectors: Sequence[torch.Tensor], round: int) -> Tuple[List[torch.Tensor], int]:
        """vectors: one (R, d) tensor per stream. Returns (one payload per local robot, non-finite mask).
        A non-finite stream is not encoded (its robots' payloads are zeros); the caller still sends
        them so that no neighbour waits, then reports the mask."""
        mask = 0 if self.plain else self._check_finite(vectors)  # plain: NaN travels, the optimizer stops
        if mask:
            return [torch.zeros(self.payload_bytes(), dtype=torch.uint8) for _ in self.ranks], mask
        if self.error_feedback and self.public is None:
            self.public = [torch.zeros(len(self.ranks), self.d, dtype=self.dtype) for _ in self.names]
        payloads, decoded = [], []
        for r, rank in enumerate(self.ranks):
            parts, mine = [], []
            for k, (name, comp) in enumerate(zip(self.names, self.compressors)):
                seed = stream_seed(self.seed, self.names, name, round, rank)
                x = vectors[k][r].detach().reshape(-1).cpu()
                if self.error_feedback:
                    assert self.public is not None
                    buf = comp.encode(x - self.public[k][r], seed)
                    q = comp.decode(buf, self.d, seed, self.dtype)
                    if self._ef_scale[k] != 1.0:
                        q.mul_(self._ef_scale[k])
                    if not bool(torch.isfinite(q).all()):
                        mask |= 1 << k
                    self.public[k][r].add_(q)
                else:
                    buf = comp.encode(x, seed)
                    if not comp.lossless:
                        q = comp.decode(buf, self.d, seed, self.dtype)
                        if not bool(torch.isfinite(q).all()):
                            mask |= 1 << k
                        mine.append(q)
                parts.append(_padded(buf, self._sizes[k]))
            payloads.append(torch.cat(parts))
            decoded.append(mine)
        self._last_decoded = decoded
        return payloads, mask

    def decoded_own(self, r: int) -> List[torch.Tensor]:
        """What receivers decode from robot r's last message (no error feedback, lossy streams)."""
        assert self._last_decoded is not None
        return self._last_decoded[r]

    def resync_payload(self, r: int) -> torch.Tensor:
        """Robot r's whole public copies, after this exchange's update, as raw bytes."""
        assert self.public is not None
        return torch.cat([_padded(p[r].contiguous().view(torch.uint8), self._resync_size) for p in self.public])

    # -- decoding ------------------------------------------------------------------------------------
    def decode(self, sender: int, payload: torch.Tensor, round: int, resync: bool) -> List[torch.Tensor]:
        """What robot `sender`'s message means here: its public copies (error feedback) or C(x_j)."""
        out = []
        offset = 0
        copies = self.copies.get(sender)
        for k, (name, comp) in enumerate(zip(self.names, self.compressors)):
            if resync:
                size = self._resync_size
                part = payload[offset:offset + self.d * self.item]
                value = _view(part, self.dtype).clone()
            else:
                size = self._sizes[k]
                part = payload[offset:offset + comp.wire_bytes(self.d)]
                seed = stream_seed(self.seed, self.names, name, round, sender)
                if self.error_feedback:
                    value = copies[k] if copies is not None else torch.zeros(self.d, dtype=self.dtype)
                    q = comp.decode(part, self.d, seed, self.dtype)
                    if self._ef_scale[k] != 1.0:
                        q.mul_(self._ef_scale[k])
                    value.add_(q)
                else:
                    value = comp.decode(part, self.d, seed, self.dtype)
            out.append(value)
            offset += size
        if self.error_feedback:
            self.copies[sender] = out
        return out

    def finish(self, peers_of: Dict[int, Sequence[int]]) -> None:
        """End of one exchange: remember who heard whom (a gloo rank drops the copies of robots that
        are no longer neighbours: a returning link is resynchronised anyway)."""
        self.exchanges += 1
        for rank, peers in peers_of.items():
            self.prev_peers[rank] = set(peers)
        if self.copies:
            keep = set().union(*peers_of.values())
            self.copies = {j: v for j, v in self.copies.items() if j in keep}

    # -- checkpoints ---------------------------------------------------------------------------------
    def state_dict(self) -> dict:
        return {"names": self.names, "exchanges": self.exchanges,
                "prev_peers": {r: sorted(p) for r, p in self.prev_peers.items()},
                "public": None if self.public is None else [p.clone() for p in self.public],
                "copies": {j: [v.clone() for v in vs] for j, vs in self.copies.items()},
                "settings": self.settings}

    def load_state_dict(self, state: dict) -> None:
        if tuple(state["names"]) != self.names or state.get("settings", self.settings) != self.settings:
            raise ValueError(f"checkpoint's message settings {state.get('settings')!r} ({state['names']}) differ "
                             f"from this optimizer's {self.settings!r}")
        self.exchanges = int(state["exchanges"])
        self.prev_peers = {int(r): set(p) for r, p in state["prev_peers"].items()}
        self.public = None if state["public"] is None else [p.clone() for p in state["public"]]
        self.copies = {int(j): [v.clone() for v in vs] for j, vs in state["copies"].items()}


def _padded(buf: torch.Tensor, size: int) -> torch.Tensor:
    if buf.numel() == size:
        return buf
    out = torch.zeros(size, dtype=torch.uint8)
    out[:buf.numel()] = buf
    return out


def _view(buf: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
    size = torch.empty((), dtype=dtype).element_size()
    return (buf.clone() if buf.storage_offset() % size else buf).view(dtype)


def mix_row(rank: int, weights: Dict[int, float], own: torch.Tensor, received: Dict[int, torch.Tensor],
            public: Optional[torch.Tensor] = None, gamma: float = 1.0) -> torch.Tensor:
    """Σⱼ wᵢⱼ xⱼ summed in rank order (bit-identical on every backend), or with error feedback
    xᵢ + γ (Σⱼ wᵢⱼ x̂ⱼ − x̂ᵢ), where `received` then holds the neighbours' public copies."""
    mine = own if public is None else public
    acc = torch.zeros_like(own)
    for j in sorted(weights):
        acc.add_(mine if j == rank else received[j], alpha=weights[j])
    if public is None:
        return acc
    return own + gamma * (acc - public)


def neighbor_sum_row(rank: int, neighbors: Sequence[int], own: torch.Tensor, received: Dict[int, torch.Tensor],
                     public: Optional[torch.Tensor] = None, gamma: float = 1.0) -> torch.Tensor:
    """Σ_{j∈Nᵢ} xⱼ, or with error feedback |Nᵢ| xᵢ + γ Σ_{j∈Nᵢ} (x̂ⱼ − x̂ᵢ)."""
    acc = torch.zeros_like(own)
    for j in sorted(neighbors):
        acc.add_(received[j])
    if public is None:
        return acc
    n = len(neighbors)
    return n * own + gamma * (acc - n * public)


def suggested_consensus_step(compressor: Compressor) -> float:
    """γ for error feedback: 1 where C(x) is close to x, smaller the less of x a message carries
    (measured on the least-squares and MNIST problems, docs/results/compression.md)."""
    if isinstance(compressor, (compression.TopK, compression.RandK)):
        return min(1.0, max(0.05, 5.0 * compressor.fraction))
    return 1.0  # QSGD too: error feedback already scales it by 1/(1 + ω)


class CodecSet:
    """One optimizer's message encodings: each stream's compressor, error feedback, γ, the seed, the
    settings text every rank compares in the hello, and one `MessageCodec` per kind of message."""

    def __init__(self, algorithm: str, streams: Sequence[str], spec: compression.CompressionSpec,
                 error_feedback: Optional[bool], consensus_step: Optional[float], seed: int, dtype: torch.dtype,
                 tensor_sizes: Sequence[int], ranks: Sequence[int], buffers: int = 0):
        compressors = compression.resolve(spec, algorithm, streams)
        lossless = all(c.lossless for c in compressors.values())
        paper = isinstance(spec, str) and spec.strip().lower() == "paper"
        self.error_feedback = (not lossless and not paper) if error_feedback is None else bool(error_feedback)
        if consensus_step is None:
            consensus_step = min(suggested_consensus_step(c) for c in compressors.values()) \
                if self.error_feedback else 1.0
        if not 0 < float(consensus_step) <= 1:
            raise ValueError(f"consensus_step must be in (0, 1], got {consensus_step!r}")
        if consensus_step != 1.0 and not self.error_feedback:
            raise ValueError("consensus_step applies to error feedback only (error_feedback=True)")
        if not isinstance(seed, int):
            raise ValueError(f"compression_seed must be an integer, got {seed!r}")
        self.algorithm, self.dtype, self.ranks = algorithm, dtype, tuple(ranks)
        self.d = sum(tensor_sizes)
        self.compressors = {s: c.bind(dtype, tensor_sizes) for s, c in compressors.items()}
        self.consensus_step, self.seed = float(consensus_step), seed
        self.text = " ".join(f"{s}={c.spec}" for s, c in self.compressors.items())
        self.settings = (f"{algorithm} {self.text} ef={int(self.error_feedback)} step={self.consensus_step:g} "
                         f"seed={seed} buffers={buffers}")
        self.codecs: Dict[tuple, MessageCodec] = {}

    def get(self, names: Tuple[str, ...]) -> MessageCodec:
        """The codec of a message carrying the streams `names`."""
        codec = self.codecs.get(names)
        if codec is None:
            unknown = [n for n in names if n not in self.compressors]
            if unknown:
                raise RuntimeError(f"{self.algorithm} sent undeclared streams {unknown} (declare them in its "
                                   "`streams`)")
            codec = self.codecs[names] = MessageCodec(
                names, self.compressors, self.d, self.dtype, self.ranks, self.error_feedback,
                self.consensus_step, self.seed, self.settings)
        return codec

    def buffers(self, numel: int, dtype: torch.dtype) -> MessageCodec:
        """The codec of the mixed module buffers (BatchNorm statistics): always uncompressed."""
        codec = self.codecs.get(("buffers",))
        if codec is None:
            codec = self.codecs[("buffers",)] = MessageCodec(
                ("buffers",), {"buffers": compression.Identity().bind(dtype, ())}, numel, dtype, self.ranks,
                settings=self.settings)
        return codec

    def state_dict(self) -> dict:
        return {"settings": self.settings,
                "codecs": {",".join(k): c.state_dict() for k, c in self.codecs.items() if not c.plain}}

    def check_settings(self, saved: dict, rank: int) -> None:
        if saved["settings"] != self.settings:
            raise ValueError(f"rank {rank}: checkpoint was saved with compression settings [{saved['settings']}], "
                             f"this optimizer has [{self.settings}]")

    def load_state_dict(self, saved: dict, rank: int) -> None:
        self.check_settings(saved, rank)
        self.codecs = {}
        for key, state in saved["codecs"].items():
            self.get(tuple(key.split(","))).load_state_dict(state)


__all__ = ["MessageCodec", "CodecSet", "NonFiniteMessage", "mix_row", "neighbor_sum_row", "stream_seed", "aligned",
           "suggested_consensus_step"]
