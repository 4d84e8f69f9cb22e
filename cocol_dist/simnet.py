"""The simulated network: N robots in one process, stacked along dim 0 of every tensor.

Same algorithms, same byte accounting as the gloo backend: an exchange is `W @ X` (or `A @ X`) over the
robots' stacked vectors, and every robot is charged exactly what its gloo process would hand to the wire
(m·d·b payload plus one 64-byte header per message to each neighbour). It exists because 100 torch
processes do not fit a small machine, and because parameter sweeps want many robots cheaply.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import List, Sequence

import torch

from .network import ALGORITHM, MONITOR, ByteCounter, HEADER_BYTES
from .rounds import TeamPlan


class TeamCounter:
    """One ByteCounter per simulated robot; `summary` adds them up, `robots` keeps them apart."""

    def __init__(self, robots: int):
        self.robots = [ByteCounter() for _ in range(robots)]

    def summary(self, purpose: str = ALGORITHM) -> dict:
        parts = [c.summary(purpose) for c in self.robots]
        out = {k: sum(p[k] for p in parts) for k in ("bytes_sent", "bytes_received", "payload_bytes_sent",
                                                      "header_bytes_sent", "messages_sent")}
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
    plan: TeamPlan
    own: List[torch.Tensor]

    def mix(self) -> List[torch.Tensor]:
        return [self.plan.weights @ v for v in self.own]

    def neighbor_sum(self) -> List[torch.Tensor]:
        return [self.plan.adjacency @ v for v in self.own]


class SimNetwork:
    """All robots of the team live in this process (`local_robots` = N); vectors are stacked (N, d)."""

    stacked = True

    def __init__(self, robots: int):
        if robots < 1:
            raise ValueError(f"the simulated network needs at least one robot, got {robots}")
        self.rank, self.world_size, self.local_robots = 0, robots, robots

    def new_counter(self) -> TeamCounter:
        return TeamCounter(self.world_size)

    def exchange(self, vectors: Sequence[torch.Tensor], plan: TeamPlan, counter: TeamCounter,
                 purpose: str = ALGORITHM, channel: int = 0) -> TeamInbox:
        n = self.world_size
        for v in vectors:
            if v.shape[0] != n:
                raise ValueError(f"simulated exchange expects vectors stacked over {n} robots, got shape "
                                 f"{tuple(v.shape)}")
        per_robot = sum(v[0].numel() for v in vectors) * vectors[0].element_size()
        adjacency = plan.adjacency.tolist()
        for i, c in enumerate(counter.robots):
            peers = [j for j in range(n) if adjacency[i][j]]
            bytes_to = {j: per_robot for j in peers}
            c.record(purpose, plan.round, bytes_to, bytes_to)
        return TeamInbox(plan, list(vectors))

    def gather(self, vector: torch.Tensor, counter: TeamCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: int = 0) -> List[torch.Tensor]:
        """Rows of `vector` (one per robot), charged as if each robot sent its row to `dst`."""
        nbytes = vector[0].numel() * vector.element_size()
        for j, c in enumerate(counter.robots):
            if j != dst:
                c.record(purpose, round, {dst: nbytes}, {})
        counter.robots[dst].record(purpose, round, {}, {j: nbytes for j in range(self.world_size) if j != dst})
        return [row.clone() for row in vector]
