"""The simulated network: N robots in one process, stacked along dim 0 of every tensor.

Same algorithms, same byte accounting as the gloo backend: an exchange is `W @ X` (or `A @ X`) over the
robots' stacked vectors, and every robot is charged exactly what its gloo process would hand to the wire
(the encoded payload plus one header per message to each neighbour). It exists because 100 torch
processes do not fit a small machine, and because parameter sweeps want many robots cheaply.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Optional, Sequence

import torch

from .codec import MessageCodec, NonFiniteMessage, OnDevice, mix_row, neighbor_sum_row
from .network import ALGORITHM, MONITOR, ByteCounter, HEADER_BYTES
from .rounds import TeamPlan


class TeamCounter:
    """One ByteCounter per simulated robot; `summary` adds them up, `robots` keeps them apart."""

    def __init__(self, robots: int):
        self.robots = [ByteCounter() for _ in range(robots)]

    def summary(self, purpose: str = ALGORITHM) -> dict:
        parts = [c.summary(purpose) for c in self.robots]
        out = {k: sum(p[k] for p in parts) for k in ("bytes_sent", "bytes_received", "payload_bytes_sent",
                                                      "header_bytes_sent", "uncompressed_bytes_sent",
                                                      "messages_sent")}
        out["compression_ratio"] = out["uncompressed_bytes_sent"] / out["bytes_sent"] if out["bytes_sent"] else 1.0
        out["header_bytes_per_message"] = HEADER_BYTES
        out["communication_seconds"] = 0.0  # in-process: no wire
        out["bytes_sent_to"], out["bytes_received_from"] = {}, {}
        return out

    def bytes_sent_in_round(self, purpose: str, round: int) -> int:
        return sum(c.bytes_sent_in_round(purpose, round) for c in self.robots)

    def state_dict(self) -> dict:
        return {"robots": [c.state_dict() for c in self.robots]}

    def load_state_dict(self, state: dict) -> None:
        for c, s in zip(self.robots, state["robots"]):
            c.load_state_dict(s)


@dataclass
class TeamInbox:
    """An uncompressed exchange of the whole team: the mixing is W @ X."""
    plan: TeamPlan
    own: List[torch.Tensor]

    def mix(self) -> List[torch.Tensor]:
        return [self.plan.weights @ v for v in self.own]

    def neighbor_sum(self) -> List[torch.Tensor]:
        return [self.plan.adjacency @ v for v in self.own]


@dataclass
class CompressedTeamInbox:
    """A compressed exchange of the whole team, mixed robot by robot with the very operations a gloo
    rank performs (`codec.mix_row`), so both backends walk bit-identical trajectories."""
    plan: TeamPlan
    own: List[torch.Tensor]
    heard: List[torch.Tensor]            # per stream, (N, d): what robot j's message means to its receivers
    public: Optional[List[torch.Tensor]]  # per stream, (N, d) public copies (error feedback), else None
    gamma: float

    def _rows(self, one):
        out = []
        for k, own in enumerate(self.own):
            rows = [one(i, own[i], {j: self.heard[k][j] for j in range(own.shape[0])},
                        None if self.public is None else self.public[k][i]) for i in range(own.shape[0])]
            out.append(torch.stack(rows).to(own.dtype))
        return out

    def mix(self) -> List[torch.Tensor]:
        return self._rows(lambda i, own, got, pub: mix_row(i, self.plan.rows[i], own, got, pub, self.gamma))

    def neighbor_sum(self) -> List[torch.Tensor]:
        neighbors = [tuple(j for j in self.plan.rows[i] if j != i) for i in range(len(self.plan.rows))]
        return self._rows(lambda i, own, got, pub: neighbor_sum_row(i, neighbors[i], own, got, pub, self.gamma))


class SimNetwork:
    """All robots of the team live in this process (`world_size` = N); vectors are stacked (N, d)."""

    stacked = True

    def __init__(self, robots: int):
        if robots < 1:
            raise ValueError(f"the simulated network needs at least one robot, got {robots}")
        self.rank, self.world_size = 0, robots

    def new_counter(self) -> TeamCounter:
        return TeamCounter(self.world_size)

    def exchange(self, vectors: Sequence[torch.Tensor], plan: TeamPlan, counter: TeamCounter,
                 purpose: str = ALGORITHM, channel: int = 0, codec: Optional[MessageCodec] = None):
        n = self.world_size
        for v in vectors:
            if v.shape[0] != n:
                raise ValueError(f"simulated exchange expects vectors stacked over {n} robots, got shape "
                                 f"{tuple(v.shape)}")
        peers = [tuple(j for j in sorted(plan.rows[i]) if j != i) for i in range(n)]
        if codec is None or codec.plain:
            per_robot = sum(v[0].numel() for v in vectors) * vectors[0].element_size()
            for i, c in enumerate(counter.robots):
                bytes_to = {j: per_robot for j in peers[i]}
                c.record(purpose, plan.round, bytes_to, bytes_to)
            return TeamInbox(plan, list(vectors))
        flat = [v.reshape(n, -1) for v in vectors]
        _, bad = codec.encode(flat, plan.round)
        if bad:
            streams = [name for k, name in enumerate(codec.names) if bad >> k & 1]
            raise NonFiniteMessage(f"simulated team, round {plan.round}: non-finite values in {streams} to be "
                                   "sent (diverged, or a 16-bit cast overflowed)")
        for i, c in enumerate(counter.robots):
            bytes_to = {j: codec.payload_bytes(codec.is_resync(i, j)) for j in peers[i]}
            bytes_from = {j: codec.payload_bytes(codec.is_resync(j, i)) for j in peers[i]}
            c.record(purpose, plan.round, bytes_to, bytes_from, raw=codec.raw_bytes())
        codec.finish({i: peers[i] for i in range(n)})
        if codec.public is not None:  # every receiver's copy of x̂_j is x̂_j itself
            heard, public = codec.public, codec.public
        else:
            heard = [torch.stack([codec.decoded_own(i)[k] if not codec.compressors[k].lossless
                                  else flat[k][i].detach().cpu() for i in range(n)]) for k in range(len(flat))]
            public = None
        own = [v.detach().cpu() for v in flat]
        inbox = CompressedTeamInbox(plan, own, heard, public, codec.gamma)
        return OnDevice(inbox, vectors)

    def gather(self, vector: torch.Tensor, counter: TeamCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: int = 0) -> List[torch.Tensor]:
        """Rows of `vector` (one per robot), charged as if each robot sent its row to `dst`."""
        nbytes = vector[0].numel() * vector.element_size()
        for j, c in enumerate(counter.robots):
            if j != dst:
                c.record(purpose, round, {dst: nbytes}, {})
        counter.robots[dst].record(purpose, round, {}, {j: nbytes for j in range(self.world_size) if j != dst})
        return [row.clone() for row in vector]
