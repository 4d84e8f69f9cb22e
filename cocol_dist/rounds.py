"""Turn a topology (graph or schedule) and a mixing rule into the local robots' plan of each round.

The graph says who talks to whom; the mixing rule (`cocol_dist.mixing`, Metropolis by default) says how
values are combined. Both are computed locally from the round number, so every rank agrees without extra
messages; the graph's hash travels in each message header to catch ranks that built a different graph.
"""
from __future__ import annotations

from typing import Optional, Sequence, Union

from . import topology as topo
from .exchange import RoundPlan
from .mixing import MixingRule, WeightRule, mixing_rule, uniform_weights
from .schedules import RoundCache

__all__ = ["RoundPlanner", "uniform_weights"]


class RoundPlanner:
    """The plans of the robots `ranks` (one rank, or a simulated team's all) under `topology`.

    `weights` is a mixing rule, a `graph -> N×N matrix` callable, or None for Metropolis.
    """

    def __init__(self, topology, world_size: int, ranks: Union[int, Sequence[int]],
                 weights: Union[None, WeightRule, MixingRule] = None):
        if topology is None:
            raise topo.TopologyError("a topology is required: pass topology=cd.topology.ring(n), a networkx "
                                     "graph, or a callable round -> graph")
        self.schedule = topo.as_schedule(topology)
        self.world_size = world_size
        self.ranks = (ranks,) if isinstance(ranks, int) else tuple(ranks)
        self.rule = mixing_rule(weights)
        self._static: Optional[RoundPlan] = None
        self._plans: RoundCache[RoundPlan] = RoundCache(self._build, size=2)
        if not self.schedule.time_varying:
            # A static graph must be connected, or some robots could never agree.
            topo.check_graph(self.schedule(0), world_size, require_connected=True)

    @property
    def rank(self) -> int:
        """The robot of a one-robot planner (a gloo process)."""
        if len(self.ranks) != 1:
            raise ValueError(f"this planner plans for {len(self.ranks)} robots; use ranks")
        return self.ranks[0]

    def _build(self, round: int) -> RoundPlan:
        if self._static is not None:  # the graph never changes: only the round does
            return self._static.at(round)
        graph = self.schedule(round)
        topo.check_graph(graph, self.world_size, round=round)
        plan = RoundPlan(round=round, ranks=self.ranks, rows=self.rule.rows(graph, self.ranks, round),
                         graph_hash=topo.graph_hash(graph), world_size=self.world_size)
        if not self.schedule.time_varying:
            self._static = plan
        return plan

    def plan(self, round: int) -> RoundPlan:
        return self._plans(round)
