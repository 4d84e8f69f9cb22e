"""The simulated network: N robots in one process, stacked along dim 0 of every tensor.

Same algorithms, same byte accounting as the gloo backend: an exchange is `W @ X` (or `A @ X`) over the
robots' stacked vectors, and every robot is charged exactly what its gloo process would hand to the wire
(the encoded payload plus one header per message to each neighbour). It exists because 100 torch
processes do not fit a small machine, and because parameter sweeps want many robots cheaply.
"""
from __future__ import annotations

from typing import List, Optional, Sequence, Tuple, Union

import torch

from .channels import DEFAULT, Channel
from .codec import MessageCodec, NonFiniteMessage
from .exchange import ALGORITHM, MONITOR, Inbox, RoundPlan, TeamCounter

__all__ = ["SimNetwork", "TeamCounter"]


class SimNetwork:
    """All robots of the team live in this process (`world_size` = N); vectors are stacked (N, d)."""

    stacked = True  # every parameter carries the robots along dim 0 (cd.StackedModel)

    def __init__(self, robots: int):
        if robots < 1:
            raise ValueError(f"the simulated network needs at least one robot, got {robots}")
        self.rank, self.world_size = 0, robots
        self.ranks: Tuple[int, ...] = tuple(range(robots))  # the robots of this process: all of them

    def new_counter(self) -> TeamCounter:
        return TeamCounter(self.world_size)

    def exchange(self, vectors: Sequence[torch.Tensor], plan: RoundPlan, counter: TeamCounter,
                 purpose: str = ALGORITHM, channel: Union[Channel, int] = DEFAULT,
                 codec: Optional[MessageCodec] = None) -> Inbox:
        n = self.world_size
        for v in vectors:
            if v.shape[0] != n:
                raise ValueError(f"simulated exchange expects vectors stacked over {n} robots, got shape "
                                 f"{tuple(v.shape)}")
        if plan.ranks != self.ranks:
            raise ValueError(f"round {plan.round}: the simulated team exchanges for all {n} robots, got a plan "
                             f"for ranks {list(plan.ranks)}")
        peers = plan.neighbors_of
        if codec is None or codec.plain:
            per_robot = sum(v[0].numel() for v in vectors) * vectors[0].element_size()
            for i, c in enumerate(counter.robots):
                bytes_to = {j: per_robot for j in peers[i]}
                c.record(purpose, plan.round, bytes_to, bytes_to)
            return Inbox(plan, [v.reshape(n, -1) for v in vectors], {}, like=vectors, dense=True)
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
        received = {j: [h[j] for h in heard] for j in range(n)}
        return Inbox(plan, own, received, public=None if public is None else list(public), gamma=codec.gamma,
                     like=vectors)

    def gather(self, vector: torch.Tensor, counter: TeamCounter, round: int = -1, dst: int = 0,
               purpose: str = MONITOR, channel: Union[Channel, int] = DEFAULT) -> List[torch.Tensor]:
        """Rows of `vector` (one per robot), charged as if each robot sent its row to `dst`."""
        nbytes = vector[0].numel() * vector.element_size()
        for j, c in enumerate(counter.robots):
            if j != dst:
                c.record(purpose, round, {dst: nbytes}, {})
        counter.robots[dst].record(purpose, round, {}, {j: nbytes for j in range(self.world_size) if j != dst})
        return [row.clone() for row in vector]
