"""Communication topologies for a team of ``n`` robots (ranks ``0..n-1``): one import for all of it.

A topology is a plain, undirected :class:`networkx.Graph` whose nodes are the ranks, as in Bluefog, or a
time-varying schedule ``round -> graph``. The pieces live in three modules, re-exported here:

* :mod:`cocol_dist.graphs`: graph generators (ring, complete, star, line, grid, disk, random geometric),
  exact λ₂, validation and the graph fingerprint.
* :mod:`cocol_dist.schedules`: time-varying schedules and the round cache they share.
* :mod:`cocol_dist.mixing`: mixing rules (Metropolis, uniform, a custom matrix).

:data:`TOPOLOGIES` and :func:`from_name` are the one place where a topology *name* (``--topology ring``)
means a graph, for the runner, the command line, the examples and the tests alike.
"""

from __future__ import annotations

from typing import Dict

from .graphs import (TopologyError, algebraic_connectivity, check_graph, complete, disk, graph_hash, grid, line,
                     random_geometric, ring, star)
from .mixing import metropolis_row, metropolis_weights
from .schedules import (Resampled, RoundCache, Schedule, Static, TimeVarying, UnreliableLinks, as_schedule,
                        cached_schedule, random_geometric_schedule, resampled, unreliable)

# the names of graphs.py, schedules.py and the two Metropolis helpers of mixing.py, as one module
__all__ = ["TOPOLOGIES", "from_name", "TopologyError", "ring", "complete", "star", "line", "grid", "disk",
           "algebraic_connectivity", "random_geometric", "metropolis_weights", "metropolis_row", "Schedule",
           "Static", "TimeVarying", "Resampled", "resampled", "random_geometric_schedule", "UnreliableLinks",
           "unreliable", "as_schedule", "RoundCache", "cached_schedule", "graph_hash", "check_graph"]


TOPOLOGIES: Dict[str, str] = {
    "ring": "cycle over the n robots (one edge for n=2)",
    "complete": "all-to-all",
    "star": "robot 0 is the hub, every other robot a leaf",
    "line": "path 0 - 1 - ... - n-1",
    "grid": "4-neighbour grid, as square as n allows (a prime n is a line)",
    "random": "one random geometric graph with algebraic connectivity 1 ± 0.01, drawn with the seed, "
              "static for the whole run",
    "random-varying": "a fresh random geometric graph with algebraic connectivity 1 ± 0.01 every round, "
                      "all of them derived from the seed",
}


def from_name(name: str, n: int, seed: int = 0):
    """The topology called ``name`` (a key of :data:`TOPOLOGIES`) over ``n`` robots.

    Returns a :class:`networkx.Graph` for the static names and a time-varying
    schedule (``round -> graph``) for ``random-varying``.  ``seed`` only
    matters for the random ones; every rank must pass the same one.  An
    unknown name raises :class:`TopologyError` listing the valid names.
    """
    if name == "ring":
        return ring(n)
    if name == "complete":
        return complete(n)
    if name == "star":
        return star(n)
    if name == "line":
        return line(n)
    if name == "grid":
        return grid(n)
    if name == "random":
        return random_geometric(n, fiedler=1.0, tol=0.01, seed=seed)
    if name == "random-varying":
        return random_geometric_schedule(n, fiedler=1.0, tol=0.01, seed=seed)
    raise TopologyError(f"unknown topology {name!r}; valid names: {', '.join(TOPOLOGIES)}")
