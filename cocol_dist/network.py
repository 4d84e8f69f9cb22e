"""The exchange path: the only module that sends or receives over torch.distributed.

One call to `ProcessGroupNetwork.exchange` is one message to each neighbour of this round's graph, and
one message is one gloo send: a 48-byte header (round, sender, graph hash, channel, message kind, payload
size, flags) followed by the payload, one contiguous byte buffer holding every stream the algorithm sends
(e.g. θ̂ and y), each encoded by its compressor (`codec.py`). Every compressor's size is fixed by its
settings and d, so the receiver posts a receive of exactly the right size; the header is checked before
the payload is used.

The first time two ranks meet on a channel they swap a 256-byte hello naming their settings (model size,
dtype, algorithm, compressors, error feedback): ranks configured differently stop there, with a message
naming both settings, before a message of an unexpected size could reach gloo (which aborts the process
on a size mismatch). Every byte handed to `isend` is counted by a `ByteCounter`, by purpose and by
neighbour, beside what the same messages would have cost uncompressed.
"""
from __future__ import annotations

import datetime
import struct
import time
import zlib
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Dict, List, Mapping, Optional, Sequence, Tuple

import torch
import torch.distributed as dist

from . import runtime
from .codec import MessageCodec, NonFiniteMessage, OnDevice, mix_row, neighbor_sum_row
from .compression import Identity

HEADER_MAGIC = 0xC0C02
HELLO_MAGIC = 0xC0C0E110
PROTOCOL_VERSION = 2
# magic, version, flags, channel, kind, round, sender, reserved, graph_hash, payload bytes
_HEADER = struct.Struct("<IHHIIqIIqQ")
HEADER_BYTES = _HEADER.size  # 48
# magic, version, dtype code, channel, sender, entries per vector, round, graph hash, settings text
_HELLO = struct.Struct("<IHHIIQqq216s")
HELLO_BYTES = _HELLO.size  # 256
FLAG_NON_FINITE = 1
ALGORITHM = "algorithm"  # traffic the learning algorithm needs
MONITOR = "monitor"      # evaluation / logging traffic, kept out of bandwidth figures
ENVIRONMENT = "environment"  # a shared simulated world's traffic (e.g. robots' actions), not learning
HANDSHAKE = "handshake"  # the one-off hello between two ranks that meet on a channel
_DTYPE_CODES = {torch.float32: 1, torch.float64: 2, torch.float16: 3, torch.bfloat16: 4}
_CODE_DTYPES = {v: k for k, v in _DTYPE_CODES.items()}
_SLOTS = 64  # tags per channel: slot 0 the hello, 1..63 the kinds of message (a hash of the stream names)


def tag(channel: int, slot: int) -> int:
    return channel * _SLOTS + slot


def kind_slot(kind: int) -> int:
    return 1 + kind % (_SLOTS - 1)


class CommunicationError(RuntimeError):
    """A message could not be exchanged, or did not match what this robot expected."""


class NeighborTimeout(CommunicationError):
    """A neighbour did not answer within the timeout."""


class MessageMismatch(CommunicationError):
    """A neighbour's header disagrees with this robot's round, graph, model size or dtype."""


@dataclass(frozen=True)
class RoundPlan:
    """Who this rank talks to in one round and with which mixing weights (self included)."""
    round: int
    rank: int
    neighbors: Tuple[int, ...]
    weights: Dict[int, float]
    graph_hash: int

    @property
    def degree(self) -> int:
        return len(self.neighbors)


@dataclass
class Inbox:
    """What one exchange delivered: this rank's own vectors and, per neighbour, what its message means
    here — its vectors (uncompressed), C(x_j) (compressed), or its public copies x̂_j (error feedback,
    then `public` holds this rank's own copies and `gamma` the consensus step)."""
    plan: RoundPlan
    own: List[torch.Tensor]
    received: Dict[int, List[torch.Tensor]]
    public: Optional[List[torch.Tensor]] = None
    gamma: float = 1.0

    def mix(self) -> List[torch.Tensor]:
        """Σ_j w_ij x_j over j ∈ {i} ∪ N_i, summed in rank order so that equal inputs give bit-identical
        results on every rank; with error feedback x_i + γ Σ_j w_ij (x̂_j − x̂_i) (codec.py)."""
        return [mix_row(self.plan.rank, self.plan.weights, v, {j: r[k] for j, r in self.received.items()},
                        None if self.public is None else self.public[k], self.gamma)
                for k, v in enumerate(self.own)]

    def neighbor_sum(self) -> List[torch.Tensor]:
        """Σ_{j ∈ N_i} x_j (unweighted; DiNNO's penalty uses it)."""
        return [neighbor_sum_row(self.plan.rank, self.plan.neighbors, v,
                                 {j: r[k] for j, r in self.received.items()},
                                 None if self.public is None else self.public[k], self.gamma)
                for k, v in enumerate(self.own)]


@dataclass
class ByteCounter:
    """Bytes handed to the wire by this rank, by purpose, neighbour and round.

    `payload` counts the encoded streams, `header` the fixed header of each message, `raw` what the
    same messages would have been uncompressed (header included)."""
    payload_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    header_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    raw_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    payload_received: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    header_received: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    messages_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    sent_to: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    received_from: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    sent_in_round: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    seconds: Dict[str, float] = field(default_factory=lambda: defaultdict(float))  # wall time inside exchanges

    def record(self, purpose: str, round: int, sent: Dict[int, int], received: Dict[int, int],
               raw: Optional[int] = None, header: int = HEADER_BYTES) -> None:
        """`sent`/`received`: payload bytes per peer; `raw`: one message's payload uncompressed."""
        for peer, nbytes in sent.items():
            self.payload_sent[purpose] += nbytes
            self.header_sent[purpose] += header
            self.raw_sent[purpose] += (nbytes if raw is None else raw) + header
            self.messages_sent[purpose] += 1
            self.sent_to[purpose][peer] += nbytes + header
            self.sent_in_round[purpose][round] += nbytes + header
        for peer, nbytes in received.items():
            self.payload_received[purpose] += nbytes
            self.header_received[purpose] += header
            self.received_from[purpose][peer] += nbytes + header

    def bytes_sent_in_round(self, purpose: str, round: int) -> int:
        return self.sent_in_round[purpose].get(round, 0)

    def summary(self, purpose: str = ALGORITHM) -> dict:
        sent = self.payload_sent[purpose] + self.header_sent[purpose]
        return {
            "bytes_sent": sent,
            "bytes_received": self.payload_received[purpose] + self.header_received[purpose],
            "payload_bytes_sent": self.payload_sent[purpose],
            "header_bytes_sent": self.header_sent[purpose],
            "uncompressed_bytes_sent": self.raw_sent[purpose],
            "compression_ratio": self.raw_sent[purpose] / sent if sent else 1.0,
            "messages_sent": self.messages_sent[purpose],
            "header_bytes_per_message": HEADER_BYTES,
            "bytes_sent_to": dict(self.sent_to[purpose]),
            "bytes_received_from": dict(self.received_from[purpose]),
            "communication_seconds": self.seconds[purpose],
        }

    def state_dict(self) -> dict:
        def plain(d):
            return {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
        return {name: {p: plain(v) if isinstance(v, dict) else v for p, v in getattr(self, name).items()}
                for name in self.__dataclass_fields__}

    def load_state_dict(self, state: dict) -> None:
        fresh = ByteCounter()
        for name in self.__dataclass_fields__:
            target = getattr(fresh, name)
            for purpose, value in state.get(name, {}).items():
                if isinstance(value, dict):
                    target[purpose].update(value)
                else:
                    target[purpose] = value
            setattr(self, name, target)


def pack_header(channel: int, kind: int, round: int, sender: int, graph_hash: int, nbytes: int,
                flags: int = 0) -> torch.Tensor:
    raw = _HEADER.pack(HEADER_MAGIC, PROTOCOL_VERSION, flags, channel, kind & 0xFFFFFFFF, round, sender, 0,
                       graph_hash, nbytes)
    return torch.frombuffer(bytearray(raw), dtype=torch.uint8)


def unpack_header(buf: torch.Tensor) -> dict:
    names = ("magic", "version", "flags", "channel", "kind", "round", "sender", "reserved", "graph_hash", "nbytes")
    return dict(zip(names, _HEADER.unpack(bytes(buf[:HEADER_BYTES].tolist()))))


def plain_codec(vectors: Sequence[torch.Tensor], rank: int) -> MessageCodec:
    """The codec of an uncompressed exchange of `vectors` (callers that pass no codec)."""
    names = tuple(f"v{k}" for k in range(len(vectors)))
    dtype = vectors[0].dtype
    d = vectors[0].numel()
    if any(v.dtype != dtype for v in vectors) or dtype not in _DTYPE_CODES:
        raise TypeError(f"exchange needs vectors of one floating dtype, got {[v.dtype for v in vectors]}")
    if any(v.numel() != d for v in vectors):
        raise ValueError(f"exchange needs vectors of one size, got {[v.numel() for v in vectors]}")
    return MessageCodec(names, {n: Identity(dtype) for n in names}, d, dtype, [rank])


class ProcessGroupNetwork:
    """Point-to-point exchange over a torch.distributed process group (gloo by default)."""

    stacked = False    # one robot per process: vectors are flat (d,)

    def __init__(self, group=None, timeout: float | None = None):
        if not dist.is_initialized():
            raise runtime.RuntimeNotInitialized(
                "the process group is not initialised: call cocol_dist.init() before building an optimizer")
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self.timeout = float(timeout if timeout is not None else runtime.timeout())
        backend = dist.get_backend(group)
        if backend != "gloo":
            # NCCL ignores tags and serialises each pair's operations, which the protocol relies on; it is
            # not supported yet. CUDA models work over gloo (messages are staged on CPU).
            raise runtime.RuntimeNotInitialized(f"cocol_dist exchanges messages over gloo; the process group uses "
                                                f"{backend!r}: call cd.init(backend='gloo')")
        self.device = torch.device("cpu")  # gloo moves CPU tensors; CUDA vectors are staged here
        self._greeted: Dict[int, Dict[int, str]] = defaultdict(dict)  # channel -> peer -> its settings
        self._kinds: Dict[Tuple[int, int], Tuple[str, ...]] = {}

    def new_counter(self) -> ByteCounter:
        return ByteCounter()

    def _in_order(self, works: Mapping[int, object], what: str, round: int):
        """Yield the peers of `works` once their receives have completed, in rank order. (gloo's
        point-to-point works only complete inside wait(), so they cannot be polled in arrival order.)"""
        for j, work in works.items():
            self._wait(work, what, j, round)
            yield j

    def _wait(self, work, what: str, peer: int, round: int) -> None:
        try:
            work.wait(timeout=datetime.timedelta(seconds=self.timeout))
        except RuntimeError as exc:  # gloo reports timeouts and closed peers as RuntimeError
            detail = str(exc).splitlines()[0]
            if "imed out" in detail:
                reason = f"did not answer within {self.timeout:g} s (stalled, or fallen behind?)"
            else:
                reason = "closed the connection (has it crashed?)"
            raise NeighborTimeout(f"rank {self.rank}, round {round}: {what} neighbour rank {peer}: it {reason} "
                                  f"[{detail[:160]}]") from None

    # -- the hello ------------------------------------------------------------------------------------
    def _hello(self, channel: int, codec: MessageCodec, plan: RoundPlan) -> torch.Tensor:
        text = codec.settings.encode()[:216]
        raw = _HELLO.pack(HELLO_MAGIC, PROTOCOL_VERSION, _DTYPE_CODES[codec.dtype], channel, self.rank, codec.d,
                          plan.round, plan.graph_hash, text)
        return torch.frombuffer(bytearray(raw), dtype=torch.uint8)

    def _greet(self, plan: RoundPlan, channel: int, codec: MessageCodec, counter: ByteCounter) -> None:
        """Swap settings with the peers met for the first time on this channel; stop on a difference."""
        round = plan.round
        new = [j for j in plan.neighbors if j not in self._greeted[channel]]
        if not new:
            return
        hello = self._hello(channel, codec, plan)
        bufs = {j: torch.empty(HELLO_BYTES, dtype=torch.uint8) for j in new}
        recvs = {j: dist.irecv(bufs[j], j, group=self.group, tag=tag(channel, 0)) for j in new}
        sends = [(j, dist.isend(hello, j, group=self.group, tag=tag(channel, 0))) for j in new]
        problems = []
        for j in self._in_order(recvs, "waiting for the hello of", round):
            magic, version, dtype_code, their_channel, sender, d, their_round, their_hash, text = _HELLO.unpack(
                bytes(bufs[j].tolist()))
            theirs = text.rstrip(b"\0").decode(errors="replace")
            me = f"rank {self.rank}"
            if magic != HELLO_MAGIC or version != PROTOCOL_VERSION:
                problems.append(f"{me}, round {round}: rank {j} did not send a cocol_dist hello (protocol "
                                f"{version}, magic {magic:#x}): another program or another cocol_dist version?")
            elif sender != j or their_channel != channel:
                problems.append(f"{me}, round {round}: expected the channel-{channel} hello of rank {j}, got "
                                f"channel {their_channel} from rank {sender}")
            elif their_round == round and their_hash != plan.graph_hash:
                problems.append(f"{me} and rank {j} disagree on the graph of round {round} (hash "
                                f"{plan.graph_hash} vs {their_hash}): every rank must build the same topology "
                                f"(same arguments and seed)")
            elif d != codec.d or _CODE_DTYPES.get(dtype_code) != codec.dtype:
                dt = _CODE_DTYPES.get(dtype_code, f"dtype code {dtype_code}")
                problems.append(f"{me}, round {round}: expects {codec.d} {codec.dtype} entries from rank {j}, "
                                f"which sent {d} {dt} (different models, algorithms or dtypes?)")
            elif theirs != codec.settings:
                problems.append(f"{me} and rank {j} are configured differently (channel {channel}): this rank "
                                f"sends [{codec.settings}], rank {j} sends [{theirs}]; every rank must use the "
                                f"same algorithm, compression and error-feedback settings")
            else:
                self._greeted[channel][j] = theirs
            if problems:  # at once: a neighbour that never answers must not hide this
                raise MessageMismatch(problems[0])
        for j, work in sends:
            self._wait(work, "sending the hello to", j, round)
        counter.record(HANDSHAKE, round, {j: HELLO_BYTES for j in new}, {j: HELLO_BYTES for j in new}, header=0)

    def _register(self, channel: int, codec: MessageCodec) -> int:
        slot = kind_slot(codec.kind)
        known = self._kinds.setdefault((channel, slot), codec.names)
        if known != codec.names:
            raise CommunicationError(f"channel {channel}: messages {known} and {codec.names} would share one tag; "
                                     "rename a stream")
        return tag(channel, slot)

    def _check_header(self, h: dict, peer: int, channel: int, kind: int, round: int, graph_hash: int,
                      nbytes: int) -> None:
        me = f"rank {self.rank}"
        if h["magic"] != HEADER_MAGIC:
            raise MessageMismatch(f"{me}, round {round}: message from rank {peer} is not a cocol_dist message "
                                  f"(magic {h['magic']:#x})")
        if h["sender"] != peer or h["channel"] != channel or h["kind"] != kind & 0xFFFFFFFF:
            raise MessageMismatch(f"{me}, round {round}: expected a channel-{channel} message from rank {peer}, got "
                                  f"channel {h['channel']} from rank {h['sender']}")
        if h["round"] != round:
            raise MessageMismatch(f"{me} is at round {round} but rank {peer} sent round {h['round']}: the robots "
                                  f"are out of step (different local_steps, or a robot resumed from another "
                                  f"checkpoint?)")
        if h["graph_hash"] != graph_hash:
            raise MessageMismatch(f"{me} and rank {peer} disagree on the graph of round {round} (hash "
                                  f"{graph_hash} vs {h['graph_hash']}): every rank must build the same topology "
                                  f"(same arguments and seed)")
        if h["nbytes"] != nbytes:
            raise MessageMismatch(f"{me}, round {round}: expects a {nbytes}-byte payload from rank {peer}, which "
                                  f"sent {h['nbytes']} bytes")

    # -- the exchange ----------------------------------------------------------------------------
    def exchange(self, vectors: Sequence[torch.Tensor], plan: RoundPlan, counter: ByteCounter,
                 purpose: str = ALGORITHM, channel: int = 0, codec: Optional[MessageCodec] = None) -> Inbox | OnDevice:
        """Send `vectors` (encoded by `codec`; uncompressed without one) to every neighbour of `plan`
        as one message each, receive theirs."""
        started = time.perf_counter()
        codec = codec if codec is not None else plain_codec(vectors, self.rank)
        peers = plan.neighbors
        data_tag = self._register(channel, codec)
        self._greet(plan, channel, codec, counter)
        payloads, bad = codec.encode([v.reshape(1, -1) for v in vectors], plan.round)
        flags = FLAG_NON_FINITE | (bad << 8) if bad else 0
        resync = {j: codec.is_resync(self.rank, j) for j in peers}
        header = pack_header(channel, codec.kind, plan.round, self.rank, plan.graph_hash, codec.payload_bytes(),
                             flags)
        message = torch.cat([header, payloads[0]])
        if any(resync.values()):
            resync_message = torch.cat([pack_header(channel, codec.kind, plan.round, self.rank, plan.graph_hash,
                                                    codec.payload_bytes(True), flags), codec.resync_payload(0)])
        buffers = {j: torch.empty(HEADER_BYTES + codec.payload_bytes(resync[j]), dtype=torch.uint8) for j in peers}
        recvs = {j: dist.irecv(buffers[j], j, group=self.group, tag=data_tag) for j in peers}
        sends = [(j, dist.isend(resync_message if resync[j] else message, j, group=self.group, tag=data_tag))
                 for j in peers]
        received, problem = {}, None
        for j in self._in_order(recvs, "waiting for the message from", plan.round):
            h = unpack_header(buffers[j])
            self._check_header(h, j, channel, codec.kind, plan.round, plan.graph_hash,
                               codec.payload_bytes(resync[j]))
            if h["flags"] & FLAG_NON_FINITE:
                streams = [n for k, n in enumerate(codec.names) if h["flags"] >> 8 & 1 << k]
                problem = problem or NonFiniteMessage(
                    f"rank {self.rank}, round {plan.round}: neighbour rank {j} sent non-finite values in {streams} "
                    "(it diverged: lower lr, check its data, or resume from an earlier checkpoint)")
                continue
            if problem is None:
                received[j] = codec.decode(j, buffers[j][HEADER_BYTES:], plan.round, resync[j])
        for j, work in sends:  # a buffer may only be reused once its isend has completed
            self._wait(work, "sending to", j, plan.round)
        if bad:
            streams = [n for k, n in enumerate(codec.names) if bad >> k & 1]
            raise NonFiniteMessage(f"rank {self.rank}, round {plan.round}: non-finite values in {streams} to be "
                                   "sent (diverged, or a 16-bit cast overflowed); lower lr, check the data, or "
                                   "resume from an earlier checkpoint")
        if problem is not None:
            raise problem
        codec.finish({self.rank: peers})
        sizes = {j: codec.payload_bytes(resync[j]) for j in peers}
        counter.record(purpose, plan.round, sizes, sizes, raw=codec.raw_bytes())
        counter.seconds[purpose] += time.perf_counter() - started
        if codec.plain:
            home = {j: [r.to(v.device).view(v.shape) for r, v in zip(vs, vectors)] for j, vs in received.items()}
            return Inbox(plan=plan, own=list(vectors), received=home)
        own = [v.reshape(-1).detach().cpu() for v in vectors]
        public = None if codec.public is None else [p[0] for p in codec.public]
        inbox = Inbox(plan=plan, own=own, received=received, public=public, gamma=codec.gamma)
        return OnDevice(inbox, vectors)

    def gather(self, vector: torch.Tensor, counter: ByteCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: int = 1_000_000) -> List[torch.Tensor] | None:
        """Collect one vector from every rank on `dst` (monitoring: metrics, consensus error), one
        message each. Returns the list in rank order on `dst`, None elsewhere."""
        home = vector.device
        vector = vector.reshape(-1).contiguous().to(self.device)
        numel, dtype = vector.numel(), vector.dtype
        nbytes = numel * vector.element_size()
        kind = zlib.crc32(b"gather")
        t = tag(channel, kind_slot(kind))
        if self.rank != dst:
            message = torch.cat([pack_header(channel, kind, round, self.rank, 0, nbytes), vector.view(torch.uint8)])
            self._wait(dist.isend(message, dst, group=self.group, tag=t), "sending monitoring data to", dst, round)
            counter.record(purpose, round, {dst: nbytes}, {})
            return None
        out: List[torch.Tensor] = [vector.clone().to(home)] * self.world_size
        for j in range(self.world_size):
            if j == dst:
                continue
            buf = torch.empty(HEADER_BYTES + nbytes, dtype=torch.uint8)
            self._wait(dist.irecv(buf, j, group=self.group, tag=t), "waiting for monitoring data from", j, round)
            self._check_header(unpack_header(buf), j, channel, kind, round, 0, nbytes)
            out[j] = buf[HEADER_BYTES:].view(dtype).clone().to(home)
        counter.record(purpose, round, {}, {j: nbytes for j in range(self.world_size) if j != dst})
        return out
