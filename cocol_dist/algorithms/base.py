"""The contract between `DecentralizedOptimizer` and one algorithm.

An algorithm sees flat vectors only (θ, the step's gradient) and a small context (`RobotContext`): the
hyperparameters, an inner optimizer step, `exchange(vectors)` for this round's neighbours, and
`fresh_gradient()` for a closure-evaluated gradient. It never touches torch.distributed, and never asks
which backend it runs on: every vector is (R, d), the R robots of this process (1 for a gloo process, N
for a simulated team) along dim 0, and every operation is row-wise.

A round is `steps_per_round()` calls to `step()`; the optimizer calls, in order,
`on_round_start` (first step of a round), `local_update` (every step), `on_round_end` (last step).
"""
from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Callable, Dict, Mapping, Optional, Protocol, Union

import torch

from ..exchange import Inbox

Number = Union[float, torch.Tensor]


@dataclass(frozen=True)
class Hyperparameter:
    default: object
    doc: str
    check: Callable[[object], bool] = lambda v: True
    requirement: str = ""


def positive(doc, default):
    return Hyperparameter(default, doc, lambda v: float(v) > 0, "must be > 0")


def non_negative(doc, default):
    return Hyperparameter(default, doc, lambda v: float(v) >= 0, "must be >= 0")


def positive_int(doc, default):
    return Hyperparameter(default, doc, lambda v: int(v) == v and int(v) >= 1, "must be an integer >= 1")


class RobotContext(Protocol):
    round: int
    local_step: int

    def hp(self, name: str) -> Number: ...
    def inner_step(self, direction: torch.Tensor) -> None: ...
    def reset_inner(self) -> None: ...
    def exchange(self, vectors: Mapping[str, torch.Tensor]) -> Inbox: ...
    def fresh_gradient(self) -> torch.Tensor: ...
    def degree(self) -> torch.Tensor:
        """Each local robot's number of neighbours this round, an (R, 1) column of θ's dtype."""


class Algorithm(abc.ABC):
    """One robot's side of a decentralized algorithm (R robots at once, row-wise).

    Abstract: a subclass that lacks `local_update` or `vectors_per_round` fails when it is built. Each
    algorithm module also holds its update as pure functions of tensors (its functional core), which the
    class calls and the reference tests call directly.
    """

    name: str = ""
    #: hyperparameters besides `lr`, with defaults (the paper codebase's, where it has one)
    hyperparameters: Dict[str, Hyperparameter] = {}
    #: which local optimizer runs the local steps, and whether its moments are reset every round
    default_inner: Optional[str] = "sgd"
    default_reset_inner: bool = False
    #: flat tensors that make up the algorithm's state (saved by state_dict)
    state_names: tuple = ()
    #: True for algorithms that average over every rank regardless of the topology
    all_to_all: bool = False
    #: the named vectors it sends (each may get its own compressor): "theta" for parameter-like vectors
    streams: tuple = ("theta",)
    #: extra options the constructor accepts (e.g. CoCoL's tracking_gradient)
    options: Dict[str, tuple] = {}

    def __init__(self, ctx: RobotContext, **options):
        self.ctx = ctx
        for name in self.state_names:
            setattr(self, name, None)
        for name, (default, allowed) in self.options.items():
            value = options.pop(name, default)
            if value not in allowed:
                raise ValueError(f"{self.name}: {name} must be one of {list(allowed)}, got {value!r}")
            setattr(self, name, value)
        if options:
            raise TypeError(f"{self.name}: unknown options {sorted(options)}")

    def steps_per_round(self) -> int:
        return int(self.ctx.hp("local_steps")) if "local_steps" in self.hyperparameters else 1

    def on_round_start(self, theta: torch.Tensor, grad: torch.Tensor) -> None:
        pass

    @abc.abstractmethod
    def local_update(self, theta: torch.Tensor, grad: torch.Tensor) -> None:
        """One local step of the round on θ (in place), given this step's gradient."""

    def on_round_end(self, theta: torch.Tensor) -> None:
        pass

    def gradients_per_round(self) -> int:
        """Gradient evaluations one round costs (documentation and stats)."""
        return self.steps_per_round()

    @abc.abstractmethod
    def vectors_per_round(self) -> int:
        """d-vectors sent to each neighbour per round (for the analytic byte count)."""

    def state_dict(self) -> dict:
        return {name: (None if getattr(self, name) is None else getattr(self, name).clone())
                for name in self.state_names}

    def load_state_dict(self, state: dict) -> None:
        missing = set(self.state_names) - set(state)
        if missing:
            raise KeyError(f"{self.name}: checkpoint lacks algorithm state {sorted(missing)}")
        for name in self.state_names:
            value = state[name]
            setattr(self, name, None if value is None else value.clone())


def clone(t: torch.Tensor) -> torch.Tensor:
    return t.detach().clone()


__all__ = ["Algorithm", "Hyperparameter", "RobotContext", "positive", "non_negative", "positive_int", "clone"]
