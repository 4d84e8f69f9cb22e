"""Time-varying topologies: schedules ``round -> graph`` and the round cache they share.

A time-varying topology is any callable ``schedule(round) -> nx.Graph``; :func:`as_schedule` turns a
graph or a callable into a schedule with a ``time_varying`` flag so callers can skip per-round work
when the graph never changes. Every schedule here depends only on its arguments and the round, so all
ranks see the same graph in the same round without communicating.
"""

from __future__ import annotations

import functools
from typing import Callable, Generic, Protocol, TypeVar

import networkx as nx
import numpy as np

from .graphs import TopologyError, _positive_int, _round_index, random_geometric

__all__ = [
    "Schedule",
    "Static",
    "TimeVarying",
    "Resampled",
    "resampled",
    "random_geometric_schedule",
    "UnreliableLinks",
    "unreliable",
    "as_schedule",
    "RoundCache",
    "cached_schedule",
]

T = TypeVar("T")


class RoundCache(Generic[T]):
    """``fn(key)`` remembered for the last ``size`` distinct integer keys (rounds, epochs).

    Every rank asks for the current round many times (once per exchange, robot and mixing rule), so the
    schedules and the round planner compute each round once. A ``functools.lru_cache`` does the work;
    pickling (for spawned workers) carries ``fn`` and ``size`` but not the cached values.
    """

    def __init__(self, fn: Callable[[int], T], size: int = 4):
        self.fn, self.size = fn, _positive_int(size, "size")
        self._reset()

    def _reset(self) -> None:
        self._get = functools.lru_cache(maxsize=self.size)(self.fn)

    def __call__(self, key: int) -> T:
        return self._get(key)

    def clear(self) -> None:
        self._get.cache_clear()

    def __getstate__(self) -> dict:
        return {"fn": self.fn, "size": self.size}

    def __setstate__(self, state: dict) -> None:
        self.fn, self.size = state["fn"], state["size"]
        self._reset()

    def __repr__(self) -> str:
        return f"RoundCache({self.fn!r}, size={self.size})"


def _frozen(fn: Callable[[int], nx.Graph], key: int) -> nx.Graph:
    # frozen, so a caller cannot silently change the copy every later caller gets
    return nx.freeze(fn(key))


def cached_schedule(fn: Callable[[int], nx.Graph], size: int = 4) -> "TimeVarying":
    """A time-varying schedule that computes ``fn(round)`` once per round (the last ``size`` rounds are
    kept, frozen). For a ``round -> graph`` function that is costly, e.g. a disk graph of positions."""
    if not callable(fn):
        raise TopologyError(f"cached_schedule needs a callable round -> graph, got {type(fn).__name__}")
    return TimeVarying(RoundCache(functools.partial(_frozen, fn), size))


class Schedule(Protocol):
    """What :func:`as_schedule` returns: ``schedule(round) -> graph`` plus a ``time_varying`` flag.

    Any callable with a boolean ``time_varying`` attribute is a schedule; a static one (``False``) lets
    callers compute per-graph quantities once.
    """

    time_varying: bool

    def __call__(self, round: int) -> nx.Graph: ...


class Static:
    """Schedule that returns the same graph every round."""

    time_varying = False

    def __init__(self, graph: nx.Graph):
        self.graph = graph

    def __call__(self, round: int) -> nx.Graph:
        _round_index(round)
        return self.graph

    def __repr__(self) -> str:
        return (
            f"Static(n={self.graph.number_of_nodes()}, "
            f"edges={self.graph.number_of_edges()})"
        )


class TimeVarying:
    """Wraps a plain ``round -> graph`` callable and marks it time-varying."""

    time_varying = True

    def __init__(self, fn: Callable[[int], nx.Graph]):
        self.fn = fn

    def __call__(self, round: int) -> nx.Graph:
        return self.fn(_round_index(round))

    def __repr__(self) -> str:
        return f"TimeVarying({self.fn!r})"


class Resampled:
    """Schedule that draws a fresh graph every ``period`` rounds.

    Round ``r`` gets ``make_graph(s)`` where ``s`` is derived only from
    ``(seed, r // period)``; every process holding an equal schedule therefore
    sees the same graph in the same round without communicating.  The last
    ``cache_size`` graphs are kept (:class:`RoundCache`), frozen so a caller
    cannot silently change the cached copy.
    """

    time_varying = True
    cache_size = 4

    def __init__(self, make_graph: Callable[[int], nx.Graph], seed: int, period: int = 1):
        if not callable(make_graph):
            raise TopologyError(
                f"make_graph must be callable, got {type(make_graph).__name__}"
            )
        self.make_graph = make_graph
        # SeedSequence needs non-negative integers.
        self.seed = _positive_int(seed, "seed", minimum=0)
        self.period = _positive_int(period, "period")
        self._graphs: RoundCache[nx.Graph] = RoundCache(self._draw, self.cache_size)

    def epoch_seed(self, epoch: int) -> int:
        """Seed passed to ``make_graph`` for epoch ``round // period``."""
        return int(np.random.SeedSequence([self.seed, epoch]).generate_state(1)[0])

    def _draw(self, epoch: int) -> nx.Graph:
        return nx.freeze(self.make_graph(self.epoch_seed(epoch)))

    def __call__(self, round: int) -> nx.Graph:
        return self._graphs(_round_index(round) // self.period)

    def __repr__(self) -> str:
        return f"Resampled({self.make_graph!r}, seed={self.seed}, period={self.period})"


def resampled(make_graph: Callable[[int], nx.Graph], seed: int, period: int = 1) -> Resampled:
    """Time-varying schedule: ``make_graph(derived_seed)`` every ``period`` rounds."""
    return Resampled(make_graph, seed, period)


def random_geometric_schedule(
    n: int, fiedler: float = 1.0, tol: float = 0.01, seed: int = 0, period: int = 1
) -> Resampled:
    """Fresh :func:`random_geometric` graph every ``period`` rounds."""
    # partial (not a lambda) keeps the schedule picklable for spawned workers.
    return Resampled(functools.partial(random_geometric, n, fiedler, tol), seed, period)


class UnreliableLinks:
    """A topology whose every edge fails independently with probability `p` in each round.

    The surviving graph of round r depends only on (seed, r) and the base topology's graph of round r,
    so every rank drops the same links without communicating; mixing weights are then computed on the
    surviving graph (Metropolis by default). Rounds may be disconnected.
    """

    time_varying = True

    def __init__(self, topology, p: float, seed: int = 0):
        if not 0.0 <= float(p) < 1.0:
            raise TopologyError(f"link failure probability must be in [0, 1), got {p!r}")
        self.base = as_schedule(topology)
        self.p = float(p)
        self.seed = _positive_int(seed, "seed", minimum=0)
        self._graphs: RoundCache[nx.Graph] = RoundCache(self._survivors, size=2)

    def _survivors(self, r: int) -> nx.Graph:
        base = self.base(r)
        edges = sorted((min(u, v), max(u, v)) for u, v in base.edges())
        rng = np.random.default_rng(np.random.SeedSequence([self.seed, r]))
        keep = rng.random(len(edges)) >= self.p
        graph = nx.Graph()
        graph.add_nodes_from(sorted(base.nodes()))
        graph.add_edges_from(e for e, k in zip(edges, keep) if k)
        return nx.freeze(graph)

    def __call__(self, round: int) -> nx.Graph:
        return self._graphs(_round_index(round))

    def __repr__(self) -> str:
        return f"UnreliableLinks({self.base!r}, p={self.p}, seed={self.seed})"


def unreliable(topology, p: float, seed: int = 0) -> UnreliableLinks:
    """Drop each edge of `topology` (graph or schedule) with probability p each round (seeded)."""
    return UnreliableLinks(topology, p, seed)


def as_schedule(topology) -> Schedule:
    """Normalise a topology: graph -> :class:`Static`, callable -> time-varying.

    A schedule (any callable with a boolean ``time_varying`` attribute, such as
    the classes of this module, static or not) is returned unchanged; any other
    callable is wrapped in :class:`TimeVarying`.
    """
    if isinstance(topology, nx.Graph):
        return Static(topology)
    if callable(topology) and isinstance(getattr(topology, "time_varying", None), bool):
        return topology
    if callable(topology):
        return TimeVarying(topology)
    raise TopologyError(
        f"topology must be a networkx.Graph or a callable round -> graph, "
        f"got {type(topology).__name__}"
    )
