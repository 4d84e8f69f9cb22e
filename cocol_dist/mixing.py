"""Mixing rules: how a robot weighs the values it hears from its neighbours in one round.

The graph says who talks to whom; a mixing rule turns the round's graph into weights. Every rule answers
the same three questions (as SGP's ``MixingManager`` does): ``row(graph, i)``, robot i's weights
``{j: w_ij}`` over ``{i} ∪ N_i``; ``matrix(graph)``, the whole N×N matrix W; and ``is_uniform``, whether
every robot weighs every robot alike. A robot needs only its own row; the simulated team uses the matrix.

* :class:`Metropolis` (the default): ``W_ij = 1 / (max(d_i, d_j) + 1)`` on edges, from neighbour degrees
  only, so a rank computes its row in O(degree) without building W.
* :class:`Uniform`: every robot weighs every robot 1/N (the exact average; all-reduce on the complete graph).
* :class:`CustomMatrix`: a user's ``graph -> N×N matrix`` callable (``weights=`` of the optimizer), checked
  every round: zero outside the neighbourhood, non-negative rows summing to 1, doubly stochastic.
"""
from __future__ import annotations

import abc
from typing import Callable, Dict, Optional, Sequence

import networkx as nx
import numpy as np

from .graphs import TopologyError, check_graph

__all__ = ["MixingRule", "Metropolis", "Uniform", "CustomMatrix", "mixing_rule", "metropolis_row",
           "metropolis_weights", "uniform_weights", "TOLERANCE", "WeightRule"]

TOLERANCE = 1e-9  # how far a custom row or column sum may stray from 1
Row = Dict[int, float]
WeightRule = Callable[[nx.Graph], np.ndarray]  # what the optimizer's weights= takes


def metropolis_row(graph: nx.Graph, i: int) -> Row:
    """Row ``i`` of the Metropolis matrix, self weight included.

    Needs only the degrees of ``i`` and its neighbours (O(degree)), so a rank
    can compute its own mixing weights without building the n×n matrix.
    Assumes a simple graph (see :func:`check_graph`).
    """
    d_i = graph.degree[i]
    row: Row = {}
    total = 0.0
    for j in graph.adj[i]:
        w = 1.0 / (max(d_i, graph.degree[j]) + 1)
        row[j] = w
        total += w
    row[i] = 1.0 - total
    return row


def metropolis_weights(graph: nx.Graph) -> np.ndarray:
    """Metropolis-Hastings mixing matrix (n×n float64).

    ``W_ij = 1 / (max(d_i, d_j) + 1)`` on edges, ``W_ii = 1 - Σ_j W_ij``.
    Symmetric and doubly stochastic for any undirected graph, with no global
    information beyond neighbour degrees.  An isolated node keeps W_ii = 1.
    Nodes must be 0..n-1.
    """
    n = graph.number_of_nodes()
    check_graph(graph, n)
    return _matrix_from_rows(n, [metropolis_row(graph, i) for i in range(n)])


def uniform_weights(graph: nx.Graph) -> np.ndarray:
    """Every node weighs every node 1/n (the exact average on a complete graph)."""
    n = graph.number_of_nodes()
    return np.full((n, n), 1.0 / n)


def _matrix_from_rows(n: int, rows: Sequence[Row]) -> np.ndarray:
    # Built from the rows so that matrix and per-rank rows agree bit for bit.
    W = np.zeros((n, n), dtype=np.float64)
    for i, row in enumerate(rows):
        for j, w in row.items():
            W[i, j] = w
    return W


class MixingRule(abc.ABC):
    """Weights of one round from its graph; see the module docstring."""

    #: every robot weighs every robot alike (1/N)
    is_uniform: bool = False

    @abc.abstractmethod
    def row(self, graph: nx.Graph, i: int, round: Optional[int] = None) -> Row:
        """Robot i's weights ``{j: w_ij}`` over ``{i} ∪ N_i``, in rank order; ``round`` names errors."""

    def rows(self, graph: nx.Graph, ranks: Sequence[int], round: Optional[int] = None) -> tuple:
        """The rows of several robots (a simulated team's, or one gloo rank's)."""
        return tuple(self.row(graph, i, round) for i in ranks)

    def matrix(self, graph: nx.Graph, round: Optional[int] = None) -> np.ndarray:
        """The whole N×N matrix W, row i equal to ``row(graph, i)`` bit for bit."""
        n = graph.number_of_nodes()
        return _matrix_from_rows(n, self.rows(graph, range(n), round))


class Metropolis(MixingRule):
    """Metropolis–Hastings weights from neighbour degrees (symmetric, doubly stochastic)."""

    def row(self, graph, i, round=None):
        row = metropolis_row(graph, i)
        return {j: row[j] for j in sorted(row)}

    def __repr__(self) -> str:
        return "Metropolis()"


class CustomMatrix(MixingRule):
    """A ``graph -> N×N matrix`` callable, validated for every row taken.

    Only the rows a process asks for are used, but the column sums are checked on the whole matrix:
    gradient tracking keeps Σᵢ yᵢ = Σᵢ gᵢ only with a doubly stochastic W. `rows` calls the callable
    once for all the rows it returns (a simulated team's N).
    """

    def __init__(self, fn: Callable[[nx.Graph], np.ndarray]):
        if not callable(fn):
            raise TopologyError(f"weights must be a callable graph -> N×N matrix, got {type(fn).__name__}")
        self.fn = fn

    def row(self, graph, i, round=None):
        return self.rows(graph, (i,), round)[0]

    def rows(self, graph, ranks, round=None):
        w = np.asarray(self.fn(graph), dtype=np.float64)
        return tuple(self._checked_row(graph, w, i, round) for i in ranks)

    def matrix(self, graph, round=None):
        n = graph.number_of_nodes()
        w = np.asarray(self.fn(graph), dtype=np.float64)
        for i in range(n):
            self._checked_row(graph, w, i, round)
        return w.copy()

    @staticmethod
    def _checked_row(graph: nx.Graph, w: np.ndarray, i: int, round: Optional[int]) -> Row:
        prefix = "" if round is None else f"round {round}: "
        n = graph.number_of_nodes()
        if w.shape != (n, n):
            raise TopologyError(f"{prefix}mixing matrix has shape {w.shape}, expected ({n}, {n})")
        allowed = set(graph.adj[i]) | {i}
        stray = [j for j in range(n) if j not in allowed and w[i, j] != 0.0]
        if stray:
            raise TopologyError(f"{prefix}mixing weight row {i} is nonzero for non-neighbours {stray}")
        if abs(w[i].sum() - 1.0) > TOLERANCE or (w[i] < 0).any():
            raise TopologyError(f"{prefix}mixing weight row {i} must be non-negative and sum to 1, "
                                f"sums to {w[i].sum():.6g}")
        columns = w.sum(axis=0)
        if np.abs(columns - 1.0).max() > TOLERANCE:
            j = int(np.abs(columns - 1.0).argmax())
            raise TopologyError(f"{prefix}mixing matrix must be doubly stochastic (gradient tracking "
                                f"relies on it); column {j} sums to {columns[j]:.6g}")
        return {j: float(w[i, j]) for j in sorted(allowed)}

    def __repr__(self) -> str:
        return f"CustomMatrix({self.fn!r})"


class Uniform(CustomMatrix):
    """1/N for every pair: the exact average, which needs the complete graph."""

    is_uniform = True

    def __init__(self):
        super().__init__(uniform_weights)

    def __repr__(self) -> str:
        return "Uniform()"


def mixing_rule(weights) -> MixingRule:
    """The rule for an optimizer's ``weights=``: None → Metropolis, a rule as it is, a callable →
    :class:`CustomMatrix` (``uniform_weights`` → :class:`Uniform`)."""
    if weights is None:
        return Metropolis()
    if isinstance(weights, MixingRule):
        return weights
    if weights is uniform_weights:
        return Uniform()
    return CustomMatrix(weights)
