"""The exchange path: the only module that sends or receives over torch.distributed.

One call to `ProcessGroupNetwork.exchange` is one message to each neighbour of this round's graph, and
one message is one gloo send: a 48-byte header (round, sender, graph hash, channel and its name
fingerprint, message kind, payload size, flags; `wire.py`) followed by the payload, one contiguous byte
buffer holding every stream the algorithm sends (e.g. θ̂ and y), each encoded by its compressor
(`codec.py`). Every compressor's size is fixed by its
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
import time
import zlib
from collections import defaultdict
from typing import Dict, List, Mapping, Optional, Sequence, Tuple, Union

import torch
import torch.distributed as dist

from . import runtime
from .channels import DEFAULT, SLOTS, Channel, as_channel
from .codec import MessageCodec, NonFiniteMessage
from .compression import Identity
from .exchange import ALGORITHM, ENVIRONMENT, HANDSHAKE, MONITOR, ByteCounter, Inbox, RoundPlan, TeamCounter
from .wire import (CODE_DTYPES, DTYPE_CODES, FLAG_NON_FINITE, HEADER_BYTES, HEADER_MAGIC, HELLO, HELLO_BYTES,
                   HELLO_MAGIC, PROTOCOL_VERSION, SETTINGS_BYTES, pack_header, unpack_header)

# The names other modules (and older callers) import from here.
__all__ = ["ProcessGroupNetwork", "CommunicationError", "NeighborTimeout", "MessageMismatch", "ByteCounter",
           "TeamCounter", "RoundPlan", "Inbox", "ALGORITHM", "MONITOR", "ENVIRONMENT", "HANDSHAKE",
           "HEADER_BYTES", "HELLO_BYTES", "HEADER_MAGIC", "HELLO_MAGIC", "PROTOCOL_VERSION", "pack_header",
           "unpack_header", "plain_codec", "kind_slot"]


def kind_slot(kind: int) -> int:
    """The tag slot of a kind of message (a hash of its stream names): 1..SLOTS-1; slot 0 is the hello."""
    return 1 + kind % (SLOTS - 1)


class CommunicationError(RuntimeError):
    """A message could not be exchanged, or did not match what this robot expected."""


class NeighborTimeout(CommunicationError):
    """A neighbour did not answer within the timeout."""


class MessageMismatch(CommunicationError):
    """A neighbour's header disagrees with this robot's round, graph, model size or dtype."""


def plain_codec(vectors: Sequence[torch.Tensor], rank: int) -> MessageCodec:
    """The codec of an uncompressed exchange of `vectors` (callers that pass no codec)."""
    names = tuple(f"v{k}" for k in range(len(vectors)))
    dtype = vectors[0].dtype
    d = vectors[0].numel()
    if any(v.dtype != dtype for v in vectors) or dtype not in DTYPE_CODES:
        raise TypeError(f"exchange needs vectors of one floating dtype, got {[v.dtype for v in vectors]}")
    if any(v.numel() != d for v in vectors):
        raise ValueError(f"exchange needs vectors of one size, got {[v.numel() for v in vectors]}")
    return MessageCodec(names, {n: Identity(dtype) for n in names}, d, dtype, [rank])


class ProcessGroupNetwork:
    """Point-to-point exchange over a torch.distributed process group (gloo): this process is one robot."""

    stacked = False    # the robot's parameters are its model's own, without a robots dimension

    def __init__(self, group=None, timeout: float | None = None):
        if not dist.is_initialized():
            raise runtime.RuntimeNotInitialized(
                "the process group is not initialised: call cocol_dist.init() before building an optimizer")
        self.group = group
        self.rank = dist.get_rank(group)
        self.world_size = dist.get_world_size(group)
        self.ranks: Tuple[int, ...] = (self.rank,)  # the robots of this process
        self.timeout = float(timeout if timeout is not None else runtime.timeout())
        backend = dist.get_backend(group)
        if backend != "gloo":
            # NCCL ignores tags and serialises each pair's operations, which the protocol relies on; it is
            # not supported yet. CUDA models work over gloo (messages are staged on CPU).
            raise runtime.RuntimeNotInitialized(f"cocol_dist exchanges messages over gloo; the process group uses "
                                                f"{backend!r}: call cd.init(backend='gloo')")
        self.device = torch.device("cpu")  # gloo moves CPU tensors; CUDA vectors are staged here
        self._greeted: Dict[int, Dict[int, str]] = defaultdict(dict)  # channel id -> peer -> its settings
        self._kinds: Dict[Tuple[int, int], Tuple[str, ...]] = {}

    def new_counter(self) -> TeamCounter:
        return TeamCounter(1)

    def _robot_plan(self, plan: RoundPlan) -> RoundPlan:
        if plan.ranks != self.ranks:
            raise ValueError(f"rank {self.rank}, round {plan.round}: a gloo process exchanges for its own robot, "
                             f"got a plan for ranks {list(plan.ranks)}")
        return plan

    def _in_order(self, works: Mapping[int, object], what: str, round: int, hint: str = ""):
        """Yield the peers of `works` once their receives have completed, in rank order. (gloo's
        point-to-point works only complete inside wait(), so they cannot be polled in arrival order.)"""
        for j, work in works.items():
            self._wait(work, what, j, round, hint)
            yield j

    def _wait(self, work, what: str, peer: int, round: int, hint: str = "") -> None:
        try:
            work.wait(timeout=datetime.timedelta(seconds=self.timeout))
        except RuntimeError as exc:  # gloo reports timeouts and closed peers as RuntimeError
            detail = str(exc).splitlines()[0]
            if "imed out" in detail:
                reason = f"did not answer within {self.timeout:g} s (stalled, or fallen behind?)"
            else:
                reason = "closed the connection (has it crashed?)"
            raise NeighborTimeout(f"rank {self.rank}, round {round}: {what} neighbour rank {peer}: it {reason} "
                                  f"[{detail[:160]}]{hint}") from None

    # -- the hello ------------------------------------------------------------------------------------
    def _hello(self, channel: Channel, codec: MessageCodec, plan: RoundPlan) -> torch.Tensor:
        text = codec.settings.encode()[:SETTINGS_BYTES]
        raw = HELLO.pack(HELLO_MAGIC, PROTOCOL_VERSION, DTYPE_CODES[codec.dtype], channel.id, self.rank, codec.d,
                         plan.round, plan.graph_hash, channel.fingerprint, text)
        return torch.frombuffer(bytearray(raw), dtype=torch.uint8)

    def _greet(self, plan: RoundPlan, channel: Channel, codec: MessageCodec, counter: ByteCounter) -> None:
        """Swap settings with the peers met for the first time on this channel; stop on a difference."""
        round = plan.round
        new = [j for j in plan.neighbors if j not in self._greeted[channel.id]]
        if not new:
            return
        hello = self._hello(channel, codec, plan)
        bufs = {j: torch.empty(HELLO_BYTES, dtype=torch.uint8) for j in new}
        recvs = {j: dist.irecv(bufs[j], j, group=self.group, tag=channel.tag(0)) for j in new}
        sends = [(j, dist.isend(hello, j, group=self.group, tag=channel.tag(0))) for j in new]
        problems = []
        hint = (f" (this rank waits on message channel {channel}: a rank that built its optimizers, or other "
                "channels, in another order uses other channels)")
        for j in self._in_order(recvs, "waiting for the hello of", round, hint):
            (magic, version, dtype_code, their_channel, sender, d, their_round, their_hash, their_fingerprint,
             text) = HELLO.unpack(bytes(bufs[j].tolist()))
            theirs = text.rstrip(b"\0").decode(errors="replace")
            me = f"rank {self.rank}"
            if magic != HELLO_MAGIC or version != PROTOCOL_VERSION:
                problems.append(f"{me}, round {round}: rank {j} did not send a cocol_dist hello (protocol "
                                f"{version}, magic {magic:#x}): another program or another cocol_dist version?")
            elif sender != j or their_channel != channel.id:
                problems.append(f"{me}, round {round}: expected the channel-{channel.id} hello of rank {j}, got "
                                f"channel {their_channel} from rank {sender}")
            elif their_fingerprint != channel.fingerprint:
                problems.append(f"{me} and rank {j} registered different message channels as id {channel.id}: "
                                f"{channel.name!r} here (fingerprint {channel.fingerprint:#x}), fingerprint "
                                f"{their_fingerprint:#x} there; every rank must create its optimizers and other "
                                "channels in the same order, with the same names")
            elif their_round == round and their_hash != plan.graph_hash:
                problems.append(f"{me} and rank {j} disagree on the graph of round {round} (hash "
                                f"{plan.graph_hash} vs {their_hash}): every rank must build the same topology "
                                f"(same arguments and seed)")
            elif d != codec.d or CODE_DTYPES.get(dtype_code) != codec.dtype:
                dt = CODE_DTYPES.get(dtype_code, f"dtype code {dtype_code}")
                problems.append(f"{me}, round {round}: expects {codec.d} {codec.dtype} entries from rank {j}, "
                                f"which sent {d} {dt} (different models, algorithms or dtypes?)")
            elif theirs != codec.settings[:SETTINGS_BYTES]:
                problems.append(f"{me} and rank {j} are configured differently (channel {channel.id}): this rank "
                                f"sends [{codec.settings}], rank {j} sends [{theirs}]; every rank must use the "
                                f"same algorithm, compression and error-feedback settings")
            else:
                self._greeted[channel.id][j] = theirs
            if problems:  # at once: a neighbour that never answers must not hide this
                raise MessageMismatch(problems[0])
        for j, work in sends:
            self._wait(work, "sending the hello to", j, round)
        counter.record(HANDSHAKE, round, {j: HELLO_BYTES for j in new}, {j: HELLO_BYTES for j in new}, header=0)

    def _register(self, channel: Channel, codec: MessageCodec) -> int:
        slot = kind_slot(codec.kind)
        known = self._kinds.setdefault((channel.id, slot), codec.names)
        if known != codec.names:
            raise CommunicationError(f"channel {channel}: messages {known} and {codec.names} would share one tag; "
                                     "rename a stream")
        return channel.tag(slot)

    def _check_header(self, h: dict, peer: int, channel: Channel, kind: int, round: int, graph_hash: int,
                      nbytes: int) -> None:
        me = f"rank {self.rank}"
        if h["magic"] != HEADER_MAGIC:
            raise MessageMismatch(f"{me}, round {round}: message from rank {peer} is not a cocol_dist message "
                                  f"(magic {h['magic']:#x})")
        if h["sender"] != peer or h["channel"] != channel.id or h["kind"] != kind & 0xFFFFFFFF:
            raise MessageMismatch(f"{me}, round {round}: expected a channel-{channel.id} message from rank {peer}, "
                                  f"got channel {h['channel']} from rank {h['sender']}")
        if h["channel_fingerprint"] != channel.fingerprint:
            raise MessageMismatch(f"{me} and rank {peer} registered different message channels as id {channel.id} "
                                  f"({channel.name!r} here): every rank must create its optimizers and other "
                                  "channels in the same order, with the same names")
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
    def exchange(self, vectors: Sequence[torch.Tensor], plan: RoundPlan, counter: TeamCounter,
                 purpose: str = ALGORITHM, channel: Union[Channel, int] = DEFAULT,
                 codec: Optional[MessageCodec] = None) -> Inbox:
        """Send `vectors` (this robot's, any shape; encoded by `codec`, uncompressed without one) to every
        neighbour of `plan` as one message each, receive theirs."""
        started = time.perf_counter()
        channel = as_channel(channel)
        plan = self._robot_plan(plan)
        robot = counter.robots[0]
        codec = codec if codec is not None else plain_codec(vectors, self.rank)
        peers = plan.neighbors
        data_tag = self._register(channel, codec)
        self._greet(plan, channel, codec, robot)
        payloads, bad = codec.encode([v.reshape(1, -1) for v in vectors], plan.round)
        flags = FLAG_NON_FINITE | (bad << 8) if bad else 0
        resync = {j: codec.is_resync(self.rank, j) for j in peers}

        def header(nbytes: int) -> torch.Tensor:
            return pack_header(channel.id, codec.kind, plan.round, self.rank, plan.graph_hash, nbytes, flags,
                               fingerprint=channel.fingerprint)
        message = torch.cat([header(codec.payload_bytes()), payloads[0]])
        if any(resync.values()):
            resync_message = torch.cat([header(codec.payload_bytes(True)), codec.resync_payload(0)])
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
        robot.record(purpose, plan.round, sizes, sizes, raw=codec.raw_bytes())
        robot.seconds[purpose] += time.perf_counter() - started
        if codec.plain:  # mixed where the vectors live, in the shape they were sent
            own = [v.reshape(1, -1) for v in vectors]
            home = {j: [r.to(v.device) for r, v in zip(vs, vectors)] for j, vs in received.items()}
            return Inbox(plan=plan, own=own, received=home, like=vectors)
        own = [v.reshape(1, -1).detach().cpu() for v in vectors]
        public = None if codec.public is None else list(codec.public)
        return Inbox(plan=plan, own=own, received=received, public=public, gamma=codec.gamma, like=vectors)

    def gather(self, vector: torch.Tensor, counter: TeamCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: Union[Channel, int] = DEFAULT) -> List[torch.Tensor] | None:
        """Collect one vector from every rank on `dst` (monitoring: metrics, consensus error), one
        message each. Returns the list in rank order on `dst`, None elsewhere."""
        channel = as_channel(channel)
        robot = counter.robots[0]
        home = vector.device
        vector = vector.reshape(-1).contiguous().to(self.device)
        numel, dtype = vector.numel(), vector.dtype
        nbytes = numel * vector.element_size()
        kind = zlib.crc32(b"gather")
        t = channel.tag(kind_slot(kind))
        if self.rank != dst:
            message = torch.cat([pack_header(channel.id, kind, round, self.rank, 0, nbytes,
                                             fingerprint=channel.fingerprint), vector.view(torch.uint8)])
            self._wait(dist.isend(message, dst, group=self.group, tag=t), "sending monitoring data to", dst, round)
            robot.record(purpose, round, {dst: nbytes}, {})
            return None
        out: List[torch.Tensor] = [vector.clone().to(home)] * self.world_size
        for j in range(self.world_size):
            if j == dst:
                continue
            buf = torch.empty(HEADER_BYTES + nbytes, dtype=torch.uint8)
            self._wait(dist.irecv(buf, j, group=self.group, tag=t), "waiting for monitoring data from", j, round)
            self._check_header(unpack_header(buf), j, channel, kind, round, 0, nbytes)
            out[j] = buf[HEADER_BYTES:].view(dtype).clone().to(home)
        robot.record(purpose, round, {}, {j: nbytes for j in range(self.world_size) if j != dst})
        return out
