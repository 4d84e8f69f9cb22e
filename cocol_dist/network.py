"""The exchange path: the only module that sends or receives over torch.distributed.

One call to `ProcessGroupNetwork.exchange` is one message to each neighbour of this round's graph:
a fixed 64-byte header (round, sender, graph hash, payload size and dtype) followed by the payload,
one flat contiguous buffer holding all the vectors the algorithm sends (e.g. θ̂ and y back to back).
The header travels first so a mismatch (another model, another round, another graph) is reported
clearly before a payload of the wrong size could reach a buffer — gloo aborts the process on that.
Every byte handed to `isend` is counted by a `ByteCounter`, split by purpose and by neighbour.
"""
from __future__ import annotations

import datetime
import time
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Dict, List, Sequence, Tuple

import torch
import torch.distributed as dist

from . import runtime

HEADER_MAGIC = 0xC0C01
HEADER_FIELDS = ("magic", "channel", "round", "sender", "graph_hash", "numel", "dtype", "reserved")
HEADER_BYTES = 8 * len(HEADER_FIELDS)
ALGORITHM = "algorithm"  # traffic the learning algorithm needs
MONITOR = "monitor"      # evaluation / logging traffic, kept out of bandwidth figures
ENVIRONMENT = "environment"  # a shared simulated world's traffic (e.g. robots' actions), not learning
_DTYPE_CODES = {torch.float32: 1, torch.float64: 2, torch.float16: 3, torch.bfloat16: 4}
_CODE_DTYPES = {v: k for k, v in _DTYPE_CODES.items()}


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
    """What one exchange delivered: this rank's own vectors and each neighbour's, valid until the next
    exchange on the same channel (the received vectors are views into reused buffers)."""
    plan: RoundPlan
    own: List[torch.Tensor]
    received: Dict[int, List[torch.Tensor]]

    def mix(self) -> List[torch.Tensor]:
        """Σ_j w_ij x_j over j ∈ {i} ∪ N_i, summed in rank order so that equal inputs give
        bit-identical results on every rank."""
        out = [torch.zeros_like(v) for v in self.own]
        for j in sorted((self.plan.rank,) + self.plan.neighbors):
            vectors = self.own if j == self.plan.rank else self.received[j]
            w = self.plan.weights[j]
            for acc, v in zip(out, vectors):
                acc.add_(v, alpha=w)
        return out

    def neighbor_sum(self) -> List[torch.Tensor]:
        """Σ_{j ∈ N_i} x_j (unweighted; DiNNO's penalty uses it)."""
        out = [torch.zeros_like(v) for v in self.own]
        for j in self.plan.neighbors:
            for acc, v in zip(out, self.received[j]):
                acc.add_(v)
        return out


@dataclass
class ByteCounter:
    """Bytes handed to the wire by this rank, by purpose, neighbour and round.

    `payload` counts the flat vectors, `header` the fixed 64-byte header of each message."""
    payload_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    header_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    payload_received: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    header_received: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    messages_sent: Dict[str, int] = field(default_factory=lambda: defaultdict(int))
    sent_to: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    received_from: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    sent_in_round: Dict[str, Dict[int, int]] = field(default_factory=lambda: defaultdict(lambda: defaultdict(int)))
    seconds: Dict[str, float] = field(default_factory=lambda: defaultdict(float))  # wall time inside exchanges

    def record(self, purpose: str, round: int, sent: Dict[int, int], received: Dict[int, int]) -> None:
        for peer, nbytes in sent.items():
            self.payload_sent[purpose] += nbytes
            self.header_sent[purpose] += HEADER_BYTES
            self.messages_sent[purpose] += 1
            self.sent_to[purpose][peer] += nbytes + HEADER_BYTES
            self.sent_in_round[purpose][round] += nbytes + HEADER_BYTES
        for peer, nbytes in received.items():
            self.payload_received[purpose] += nbytes
            self.header_received[purpose] += HEADER_BYTES
            self.received_from[purpose][peer] += nbytes + HEADER_BYTES

    def bytes_sent_in_round(self, purpose: str, round: int) -> int:
        return self.sent_in_round[purpose].get(round, 0)

    def summary(self, purpose: str = ALGORITHM) -> dict:
        return {
            "bytes_sent": self.payload_sent[purpose] + self.header_sent[purpose],
            "bytes_received": self.payload_received[purpose] + self.header_received[purpose],
            "payload_bytes_sent": self.payload_sent[purpose],
            "header_bytes_sent": self.header_sent[purpose],
            "messages_sent": self.messages_sent[purpose],
            "header_bytes_per_message": HEADER_BYTES,
            "bytes_sent_to": dict(self.sent_to[purpose]),
            "bytes_received_from": dict(self.received_from[purpose]),
            "communication_seconds": self.seconds[purpose],
        }

    def state_dict(self) -> dict:
        plain = lambda d: {k: (dict(v) if isinstance(v, dict) else v) for k, v in d.items()}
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


def _header(channel: int, round: int, sender: int, graph_hash: int, numel: int, dtype: torch.dtype):
    return torch.tensor([HEADER_MAGIC, channel, round, sender, graph_hash, numel, _DTYPE_CODES[dtype], 0],
                        dtype=torch.int64)


class ProcessGroupNetwork:
    """Point-to-point exchange over a torch.distributed process group (gloo by default)."""

    stacked = False    # one robot per process: vectors are flat (d,)
    local_robots = 1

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
            # NCCL ignores tags and serialises each pair's operations, which the header-first protocol
            # relies on; it is not supported yet. CUDA models work over gloo (messages are staged on CPU).
            raise runtime.RuntimeNotInitialized(f"cocol_dist exchanges messages over gloo; the process group uses "
                                                f"{backend!r}: call cd.init(backend='gloo')")
        self.device = torch.device("cpu")  # gloo moves CPU tensors; CUDA vectors are staged here
        self._send_buffers: Dict[tuple, torch.Tensor] = {}
        self._recv_buffers: Dict[tuple, torch.Tensor] = {}

    def new_counter(self) -> ByteCounter:
        return ByteCounter()

    # -- buffers ---------------------------------------------------------------------------------
    def _buffer(self, pool: dict, key: tuple, numel: int, dtype: torch.dtype) -> torch.Tensor:
        buf = pool.get(key)
        if buf is None or buf.numel() != numel or buf.dtype != dtype:
            buf = pool[key] = torch.empty(numel, dtype=dtype, device=self.device)
        return buf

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

    def _check_header(self, hdr: torch.Tensor, peer: int, channel: int, round: int, graph_hash: int,
                      numel: int, dtype: torch.dtype) -> None:
        h = dict(zip(HEADER_FIELDS, hdr.tolist()))
        me = f"rank {self.rank}"
        if h["magic"] != HEADER_MAGIC:
            raise MessageMismatch(f"{me}, round {round}: message from rank {peer} is not a cocol_dist message "
                                  f"(magic {h['magic']:#x})")
        if h["sender"] != peer or h["channel"] != channel:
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
        if h["numel"] != numel or _CODE_DTYPES.get(h["dtype"]) != dtype:
            theirs = _CODE_DTYPES.get(h["dtype"], f"dtype code {h['dtype']}")
            raise MessageMismatch(f"{me}, round {round}: expects {numel} {dtype} entries from rank {peer}, which "
                                  f"sent {h['numel']} {theirs} (different models, algorithms or dtypes?)")

    # -- the exchange ----------------------------------------------------------------------------
    def exchange(self, vectors: Sequence[torch.Tensor], plan: RoundPlan, counter: ByteCounter,
                 purpose: str = ALGORITHM, channel: int = 0) -> Inbox:
        """Send the concatenation of `vectors` to every neighbour of `plan`, receive theirs."""
        started = time.perf_counter()
        dtype = vectors[0].dtype
        if any(v.dtype != dtype for v in vectors) or dtype not in _DTYPE_CODES:
            raise TypeError(f"exchange needs vectors of one floating dtype, got {[v.dtype for v in vectors]}")
        sizes = [v.numel() for v in vectors]
        numel = sum(sizes)
        payload = self._buffer(self._send_buffers, (channel,), numel, dtype)
        for part, v in zip(torch.split(payload, sizes), vectors):
            part.copy_(v.reshape(-1))
        header = _header(channel, plan.round, self.rank, plan.graph_hash, numel, dtype).to(self.device)
        peers = plan.neighbors
        # Distinct tags per channel and per kind keep headers, payloads and optimizers apart.
        htag, ptag = 2 * channel, 2 * channel + 1
        recv_headers = {j: torch.empty(len(HEADER_FIELDS), dtype=torch.int64, device=self.device) for j in peers}
        header_recvs = {j: dist.irecv(recv_headers[j], j, group=self.group, tag=htag) for j in peers}
        sends = []
        for j in peers:
            sends.append((j, dist.isend(header, j, group=self.group, tag=htag)))
            sends.append((j, dist.isend(payload, j, group=self.group, tag=ptag)))
        payload_recvs = {}
        for j in peers:
            self._wait(header_recvs[j], "waiting for the header from", j, plan.round)
            self._check_header(recv_headers[j], j, channel, plan.round, plan.graph_hash, numel, dtype)
            buf = self._buffer(self._recv_buffers, (channel, j), numel, dtype)
            payload_recvs[j] = (buf, dist.irecv(buf, j, group=self.group, tag=ptag))
        received = {}
        for j, (buf, work) in payload_recvs.items():
            self._wait(work, "waiting for the payload from", j, plan.round)
            received[j] = [part.to(v.device) for part, v in zip(torch.split(buf, sizes), vectors)]
        for j, work in sends:  # a buffer may only be reused once its isend has completed
            self._wait(work, "sending to", j, plan.round)
        nbytes = numel * payload.element_size()
        counter.record(purpose, plan.round, {j: nbytes for j in peers}, {j: nbytes for j in peers})
        counter.seconds[purpose] += time.perf_counter() - started
        return Inbox(plan=plan, own=list(vectors), received=received)

    def gather(self, vector: torch.Tensor, counter: ByteCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: int = 1_000_000) -> List[torch.Tensor] | None:
        """Collect one vector from every rank on `dst` (monitoring: metrics, consensus error).
        Returns the list in rank order on `dst`, None elsewhere."""
        home = vector.device
        vector = vector.reshape(-1).contiguous().to(self.device)
        numel, dtype = vector.numel(), vector.dtype
        peers = tuple(j for j in range(self.world_size) if j != dst) if self.rank == dst else (dst,)
        htag, ptag = 2 * channel, 2 * channel + 1
        nbytes = numel * vector.element_size()
        if self.rank != dst:
            header = _header(channel, round, self.rank, 0, numel, dtype).to(self.device)
            works = [dist.isend(header, dst, group=self.group, tag=htag),
                     dist.isend(vector, dst, group=self.group, tag=ptag)]
            for work in works:
                self._wait(work, "sending monitoring data to", dst, round)
            counter.record(purpose, round, {dst: nbytes}, {})
            return None
        out = [None] * self.world_size
        out[dst] = vector.clone().to(home)
        for j in peers:
            hdr = torch.empty(len(HEADER_FIELDS), dtype=torch.int64, device=self.device)
            self._wait(dist.irecv(hdr, j, group=self.group, tag=htag), "waiting for monitoring data from", j, round)
            self._check_header(hdr, j, channel, round, 0, numel, dtype)
            buf = torch.empty(numel, dtype=dtype, device=self.device)
            self._wait(dist.irecv(buf, j, group=self.group, tag=ptag), "waiting for monitoring data from", j, round)
            out[j] = buf.to(home)
        counter.record(purpose, round, {}, {j: nbytes for j in peers})
        return out
