"""Turn a topology (graph or schedule) and a mixing rule into this rank's per-round plan.

The graph says who talks to whom; the mixing rule (Metropolis by default) says how values are combined.
Both are computed locally from the round number, so every rank agrees without extra messages; the
graph's hash travels in each message header to catch ranks that built a different graph.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, Dict, Optional, Tuple

import numpy as np
import networkx as nx
import torch

from . import topology as topo
from .network import RoundPlan

WeightRule = Callable[[nx.Graph], np.ndarray]


@dataclasses.dataclass(frozen=True)
class TeamPlan:
    """One round for every robot at once (the simulated network): W and the adjacency as matrices."""
    round: int
    weights: torch.Tensor     # (N, N) mixing matrix
    adjacency: torch.Tensor   # (N, N) 0/1
    degrees: torch.Tensor     # (N, 1)
    graph_hash: int
    rows: Tuple[Dict[int, float], ...] = ()  # robot i's weights {j: w_ij}, as `plan()` gives rank i


def uniform_weights(graph: nx.Graph) -> np.ndarray:
    """Every node weighs every node 1/n (the exact average on a complete graph)."""
    n = graph.number_of_nodes()
    return np.full((n, n), 1.0 / n)


class RoundPlanner:
    def __init__(self, topology, world_size: int, rank: int, weights: Optional[WeightRule] = None):
        if topology is None:
            raise topo.TopologyError("a topology is required: pass topology=cd.topology.ring(n), a networkx "
                                     "graph, or a callable round -> graph")
        self.schedule = topo.as_schedule(topology)
        self.world_size, self.rank, self.weights = world_size, rank, weights
        self._last: Optional[RoundPlan] = None
        if not self.schedule.time_varying:
            # A static graph must be connected, or some robots could never agree.
            topo.check_graph(self.schedule(0), world_size, require_connected=True)

    def plan(self, round: int) -> RoundPlan:
        last = self._last
        if last is not None and (last.round == round or not self.schedule.time_varying):
            if last.round != round:
                last = self._last = dataclasses.replace(last, round=round)
            return last
        graph = self.schedule(round)
        topo.check_graph(graph, self.world_size, round=round)
        neighbors = tuple(sorted(graph.neighbors(self.rank)))
        if self.weights is None:
            row = topo.metropolis_row(graph, self.rank)
        else:
            row = self._row_from_matrix(self.weights(graph), neighbors, round)
        self._last = RoundPlan(round=round, rank=self.rank, neighbors=neighbors, weights=row,
                               graph_hash=topo.graph_hash(graph))
        return self._last

    def team_plan(self, round: int, dtype=torch.float32) -> TeamPlan:
        """The plan of every robot for `round` (simulated network), with the rows `plan()` gives each rank."""
        key = (round if self.schedule.time_varying else 0, dtype)
        cached = getattr(self, "_team_cache", None)
        if cached is None or cached[0] != key:
            graph = self.schedule(round)
            topo.check_graph(graph, self.world_size, round=round)
            matrix = None if self.weights is None else self.weights(graph)
            W = np.zeros((self.world_size, self.world_size))
            rows = []
            for i in range(self.world_size):
                if matrix is None:
                    row = topo.metropolis_row(graph, i)
                else:
                    row = self._row_from_matrix(matrix, tuple(sorted(graph.neighbors(i))), round, rank=i)
                for j, w in row.items():
                    W[i, j] = w
                rows.append(row)
            A = nx.to_numpy_array(graph, nodelist=range(self.world_size))
            plan = TeamPlan(round=round, weights=torch.tensor(W, dtype=dtype),
                            adjacency=torch.tensor(A, dtype=dtype),
                            degrees=torch.tensor(A.sum(1, keepdims=True), dtype=dtype),
                            graph_hash=topo.graph_hash(graph), rows=tuple(rows))
            self._team_cache = cached = (key, plan)
        plan = cached[1]
        return plan if plan.round == round else dataclasses.replace(plan, round=round)

    def _row_from_matrix(self, matrix, neighbors, round, rank=None) -> dict:
        w = np.asarray(matrix, dtype=np.float64)
        if w.shape != (self.world_size, self.world_size):
            raise topo.TopologyError(f"round {round}: mixing matrix has shape {w.shape}, expected "
                                     f"({self.world_size}, {self.world_size})")
        i = self.rank if rank is None else rank
        allowed = set(neighbors) | {i}
        stray = [j for j in range(self.world_size) if j not in allowed and w[i, j] != 0.0]
        if stray:
            raise topo.TopologyError(f"round {round}: mixing weight row {i} is nonzero for non-neighbours {stray}")
        if abs(w[i].sum() - 1.0) > 1e-9 or (w[i] < 0).any():
            raise topo.TopologyError(f"round {round}: mixing weight row {i} must be non-negative and sum to 1, "
                                     f"sums to {w[i].sum():.6g}")
        columns = w.sum(axis=0)
        if np.abs(columns - 1.0).max() > 1e-9:
            j = int(np.abs(columns - 1.0).argmax())
            raise topo.TopologyError(f"round {round}: mixing matrix must be doubly stochastic (gradient tracking "
                                     f"relies on it); column {j} sums to {columns[j]:.6g}")
        return {j: float(w[i, j]) for j in sorted(allowed)}
