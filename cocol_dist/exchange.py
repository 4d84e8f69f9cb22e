"""The team model both backends share: one plan, one inbox, one counter type.

A process holds R robots: R = 1 for a gloo process, R = N for the simulated team. Every tensor the
optimizer and the algorithms see carries them along dim 0, (R, d), so no code above the networks asks
which backend it runs on:

* `RoundPlan`: one round for the local robots: their global `ranks`, each one's mixing `rows`
  ({j: w_ij} over {i} ∪ N_i), the graph hash; `degrees()` as an (R, 1) column, and the whole team's W and
  adjacency as matrices when every robot is local.
* `Inbox`: what one exchange delivered; `mix()` and `neighbor_sum()` return (R, d) per stream, robot by
  robot with the very operations of `codec.mix_row` (so the backends walk bit-identical trajectories), or
  as one matrix product for an uncompressed exchange of a whole simulated team.
* `TeamCounter`: one `ByteCounter` per local robot; `summary` adds them up.
* `Network`: the protocol both backends implement (`ProcessGroupNetwork`, `SimNetwork`).
"""
from __future__ import annotations

import dataclasses
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Dict, List, Optional, Protocol, Sequence, Tuple, Union

import torch

from .channels import Channel
from .codec import MessageCodec, mix_row, neighbor_sum_row
from .wire import HEADER_BYTES

ALGORITHM = "algorithm"  # traffic the learning algorithm needs
MONITOR = "monitor"      # evaluation / logging traffic, kept out of bandwidth figures
ENVIRONMENT = "environment"  # a shared simulated world's traffic (e.g. robots' actions), not learning
HANDSHAKE = "handshake"  # the one-off hello between two ranks that meet on a channel

Row = Dict[int, float]


@dataclass(frozen=True)
class RoundPlan:
    """Who the local robots talk to in one round and with which weights (self included).

    `rows[r]` belongs to global rank `ranks[r]`; its keys are that robot and its neighbours.
    """
    round: int
    ranks: Tuple[int, ...]
    rows: Tuple[Row, ...]
    graph_hash: int
    world_size: int
    # tensors derived from the rows, per (what, dtype, device); shared by `at()` copies of the same graph
    _derived: dict = field(default_factory=dict, compare=False, repr=False)

    @classmethod
    def for_robot(cls, round: int, rank: int, weights: Row, graph_hash: int, world_size: int) -> "RoundPlan":
        """The plan of one robot (a gloo process) from its row of weights."""
        return cls(round, (rank,), ({j: weights[j] for j in sorted(weights)},), graph_hash, world_size)

    def at(self, round: int) -> "RoundPlan":
        """The same graph and weights in another round (a static topology)."""
        return self if round == self.round else dataclasses.replace(self, round=round)

    @property
    def neighbors_of(self) -> Tuple[Tuple[int, ...], ...]:
        """Each local robot's neighbours, in rank order."""
        got = self._derived.get("neighbors")
        if got is None:
            got = self._derived["neighbors"] = tuple(
                tuple(j for j in sorted(row) if j != i) for i, row in zip(self.ranks, self.rows))
        return got

    def _one(self, what: str) -> int:
        if len(self.ranks) != 1:
            raise ValueError(f"round {self.round}: {what} is asked of a plan for one robot, this one holds "
                             f"{len(self.ranks)}; use rows / neighbors_of")
        return 0

    @property
    def rank(self) -> int:
        """The robot of a one-robot plan."""
        return self.ranks[self._one("rank")]

    @property
    def neighbors(self) -> Tuple[int, ...]:
        """The neighbours of a one-robot plan."""
        return self.neighbors_of[self._one("neighbors")]

    @property
    def weights(self) -> Row:
        """The row of a one-robot plan."""
        return self.rows[self._one("weights")]

    @property
    def degree(self) -> int:
        return len(self.neighbors)

    def _tensor(self, what: str, like: torch.Tensor, build) -> torch.Tensor:
        key = (what, like.dtype, like.device)
        got = self._derived.get(key)
        if got is None:
            got = self._derived[key] = build().to(dtype=like.dtype, device=like.device)
        return got

    def degrees(self, like: torch.Tensor) -> torch.Tensor:
        """Each local robot's number of neighbours, an (R, 1) column of `like`'s dtype and device."""
        return self._tensor("degrees", like, lambda: torch.tensor(
            [[float(len(nb))] for nb in self.neighbors_of], dtype=torch.float64))

    def _dense(self, what: str, like: torch.Tensor, value) -> torch.Tensor:
        if self.ranks != tuple(range(self.world_size)):
            raise ValueError(f"round {self.round}: the {what} matrix needs every robot of the team in this "
                             f"process, this plan holds ranks {list(self.ranks)}")

        def build():
            m = torch.zeros(self.world_size, self.world_size, dtype=torch.float64)
            for i, row in enumerate(self.rows):
                for j, w in row.items():
                    m[i, j] = value(i, j, w)
            return m
        return self._tensor(what, like, build)

    def weight_matrix(self, like: torch.Tensor) -> torch.Tensor:
        """W (N×N), row i equal to `rows[i]`."""
        return self._dense("weight", like, lambda i, j, w: w)

    def adjacency(self, like: torch.Tensor) -> torch.Tensor:
        """The 0/1 adjacency (N×N) of the round's graph."""
        return self._dense("adjacency", like, lambda i, j, w: float(i != j))


@dataclass
class Inbox:
    """What one exchange delivered to the local robots.

    `own`: per stream, the local robots' vectors (R, d) as the mixing uses them; `received`: per sender,
    what its message means here: its vectors (uncompressed), C(x_j) (compressed) or its public copies
    x̂_j (error feedback: `public` then holds the local robots' own copies (R, d), `gamma` the consensus
    step). `like`: the vectors that were sent; results return to their device and shape. `dense`: an
    uncompressed exchange of a whole simulated team, mixed as one matrix product.
    """
    plan: RoundPlan
    own: List[torch.Tensor]
    received: Dict[int, List[torch.Tensor]]
    public: Optional[List[torch.Tensor]] = None
    gamma: float = 1.0
    like: Optional[Sequence[torch.Tensor]] = None
    dense: bool = False

    def _home(self, values: List[torch.Tensor]) -> List[torch.Tensor]:
        if self.like is None:
            return values
        return [v.to(x.device).view(x.shape) for v, x in zip(values, self.like)]

    def _robot_by_robot(self, one) -> List[torch.Tensor]:
        out = []
        for k, own in enumerate(self.own):
            rows = [one(r, i, own[r], {j: got[k] for j, got in self.received.items()},
                        None if self.public is None else self.public[k][r])
                    for r, i in enumerate(self.plan.ranks)]
            out.append(torch.stack(rows).to(own.dtype))
        return out

    def mix(self) -> List[torch.Tensor]:
        """Σ_j w_ij x_j over j ∈ {i} ∪ N_i for every local robot i, summed in rank order so that equal
        inputs give bit-identical results on every backend; with error feedback x_i + γ Σ_j w_ij (x̂_j − x̂_i)."""
        if self.dense:
            return self._home([self.plan.weight_matrix(v) @ v for v in self.own])
        rows = self.plan.rows
        return self._home(self._robot_by_robot(
            lambda r, i, own, got, pub: mix_row(i, rows[r], own, got, pub, self.gamma)))

    def neighbor_sum(self) -> List[torch.Tensor]:
        """Σ_{j ∈ N_i} x_j (unweighted; DiNNO's penalty uses it)."""
        if self.dense:
            return self._home([self.plan.adjacency(v) @ v for v in self.own])
        neighbors = self.plan.neighbors_of
        return self._home(self._robot_by_robot(
            lambda r, i, own, got, pub: neighbor_sum_row(i, neighbors[r], own, got, pub, self.gamma)))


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


class TeamCounter:
    """One `ByteCounter` per local robot (one in a gloo process, N in a simulated team); `summary` adds
    them up, `robots` keeps them apart."""

    def __init__(self, robots: int):
        self.robots = [ByteCounter() for _ in range(robots)]

    def summary(self, purpose: str = ALGORITHM) -> dict:
        parts = [c.summary(purpose) for c in self.robots]
        out = {k: sum(p[k] for p in parts) for k in ("bytes_sent", "bytes_received", "payload_bytes_sent",
                                                      "header_bytes_sent", "uncompressed_bytes_sent",
                                                      "messages_sent", "communication_seconds")}
        out["compression_ratio"] = out["uncompressed_bytes_sent"] / out["bytes_sent"] if out["bytes_sent"] else 1.0
        out["header_bytes_per_message"] = HEADER_BYTES
        for key in ("bytes_sent_to", "bytes_received_from"):
            merged: Dict[int, int] = defaultdict(int)
            for p in parts:
                for peer, nbytes in p[key].items():
                    merged[peer] += nbytes
            out[key] = dict(merged)
        return out

    def bytes_sent_in_round(self, purpose: str, round: int) -> int:
        return sum(c.bytes_sent_in_round(purpose, round) for c in self.robots)

    def state_dict(self) -> dict:
        return {"robots": [c.state_dict() for c in self.robots]}

    def load_state_dict(self, state: dict) -> None:
        # a one-robot checkpoint from before the team model saved its ByteCounter's state itself
        robots = state["robots"] if "robots" in state else [state]
        if len(robots) != len(self.robots):
            raise ValueError(f"checkpoint counts bytes for {len(robots)} robots, this process holds "
                             f"{len(self.robots)}")
        for c, s in zip(self.robots, robots):
            c.load_state_dict(s)


class Network(Protocol):
    """The exchange backend an optimizer drives: `ProcessGroupNetwork` (one robot per process) or
    `SimNetwork` (the whole team in one process). Both hold R local robots (`ranks`; R = 1 or N) and
    take and return (R, d) tensors, `RoundPlan`s and `TeamCounter`s; `stacked` says whether the model's
    own parameters carry the robots along dim 0 (the simulated team's `StackedModel`)."""

    rank: int
    world_size: int
    ranks: Tuple[int, ...]
    stacked: bool

    def new_counter(self) -> TeamCounter: ...

    def exchange(self, vectors: Sequence[torch.Tensor], plan: RoundPlan, counter: TeamCounter,
                 purpose: str = ..., channel: Union[Channel, int] = ...,
                 codec: Optional[MessageCodec] = ...) -> Inbox: ...

    def gather(self, vector: torch.Tensor, counter: TeamCounter, round: int = ..., dst: int = ...,
               purpose: str = ..., channel: Union[Channel, int] = ...) -> Optional[List[torch.Tensor]]: ...
