"""The run's optimizer and graph: `build_optimizer` makes a `DecentralizedOptimizer` for a team, or a
`CentralizedOptimizer` for the pooled-data reference, which has the same interface (rounds, counters,
traffic, gather), so the training loop treats both alike."""
from __future__ import annotations

import argparse
from typing import Callable, Dict, Optional, Tuple, Union

import torch

from .. import topology as topo
from ..optimizer import INNER_OPTIMIZERS, DecentralizedOptimizer
from ..simnet import SimNetwork
from .task import CENTRALIZED, Task


class CentralizedOptimizer(torch.optim.Optimizer):
    """One model trained on the pooled data: an inner torch optimizer (Adam, AdamW or SGD), with a round
    every `local_steps` steps and the counters, traffic and gather of a `DecentralizedOptimizer` for a
    team of one that never communicates. Its `param_groups` are the inner optimizer's, so an lr
    scheduler acting on it steers the inner one."""

    algorithm_name = CENTRALIZED

    def __init__(self, params, lr: float, local_steps: int = 1, inner: str = "adam"):
        if isinstance(lr, bool) or not isinstance(lr, (int, float)) or not lr > 0:
            raise ValueError(f"lr must be a positive number, got {lr!r}")
        if isinstance(local_steps, bool) or int(local_steps) != local_steps or local_steps < 1:
            raise ValueError(f"{CENTRALIZED}: local_steps must be an integer >= 1, got {local_steps!r}")
        if inner not in INNER_OPTIMIZERS:
            raise ValueError(f"unknown inner optimizer {inner!r}; choose one of {sorted(INNER_OPTIMIZERS)}")
        super().__init__(params, {"lr": lr})
        self.inner_name, self.local_steps = inner, int(local_steps)
        self._inner = INNER_OPTIMIZERS[inner](self.param_groups, lr=lr)  # shares these group dicts
        self.param_groups = self._inner.param_groups
        self.round = self.steps = 0

    @property
    def gradient_evaluations(self) -> int:
        return self.steps  # one gradient per step

    @property
    def round_completed(self) -> bool:
        """True right after a step that finished a round (every `local_steps` steps)."""
        return self.steps > 0 and self.steps % self.local_steps == 0

    @property
    def flat(self) -> torch.Tensor:
        """The model's parameters as one vector (as a robot's `DecentralizedOptimizer.flat`)."""
        return torch.cat([p.detach().reshape(-1) for g in self.param_groups for p in g["params"]])

    def step(self, closure: Optional[Callable] = None):
        loss = self._inner.step(closure)
        self.steps += 1
        if self.round_completed:
            self.round += 1
        return loss

    def stats(self) -> Dict:
        """The counters of `DecentralizedOptimizer.stats()` that apply: rounds, steps, gradients, no traffic."""
        return {"algorithm": CENTRALIZED, "rank": 0, "world_size": 1, "round": self.round, "steps": self.steps,
                "gradient_evaluations": self.gradient_evaluations, "bytes_sent": 0, "communication_seconds": 0.0}

    def local_traffic(self):
        """Bytes sent, payload bytes, monitoring bytes and uncompressed bytes: nothing, ever."""
        return [(0, 0, 0, 0)]

    def gather(self, vector: torch.Tensor, dst: int = 0):
        """`vector` of every robot, in rank order: this one's."""
        return [vector]

    def state_dict(self) -> dict:
        return {"inner": self._inner.state_dict(),
                "centralized": {"round": self.round, "steps": self.steps, "local_steps": self.local_steps}}

    def load_state_dict(self, state_dict: dict) -> None:
        counters = state_dict.get("centralized")
        if counters is None:
            raise ValueError("not a CentralizedOptimizer state_dict (no 'centralized' entry)")
        self._inner.load_state_dict(state_dict["inner"])
        self.param_groups = self._inner.param_groups  # loading replaced the group dicts
        self.round, self.steps = counters["round"], counters["steps"]

    def __repr__(self) -> str:
        return f"CentralizedOptimizer(inner={self.inner_name!r}, local_steps={self.local_steps}, round={self.round})"


RunOptimizer = Union[CentralizedOptimizer, DecentralizedOptimizer]


def build_optimizer(params, algorithm: str, opt_cfg: dict, graph=None, network=None, link_failure: float = 0.0,
                    seed: int = 0) -> Tuple[RunOptimizer, dict]:
    """The run's optimizer over `params` and what its defaults resolved to (for config.json).

    opt_cfg: `optimizer_config`'s keywords (its lr_final is the scheduler's, not the optimizer's).
    graph: the team's graph or schedule (unused by centralized); `link_failure` drops its edges."""
    cfg = {k: v for k, v in opt_cfg.items() if k != "lr_final"}
    if algorithm == CENTRALIZED:
        return CentralizedOptimizer(params, **cfg), {}
    topology = topo.unreliable(graph, link_failure, seed) if link_failure else graph
    opt = DecentralizedOptimizer(params, algorithm=algorithm, topology=topology, network=network, **cfg)
    return opt, {"compression": opt.compression, "error_feedback": opt.error_feedback,
                 "consensus_step": opt.consensus_step}


def run_graph(task: Task, cfg: dict, n: int):
    """The graph (or schedule) a run's --topology names: the task's own, or one of the runner's."""
    if cfg["algorithm"] == CENTRALIZED:
        return None
    if cfg["topology"] in task.topologies:
        return task.topology(cfg, n)
    return topo.from_name(cfg["topology"], n, cfg["seed"])


def dry_run_optimizer(task: Task, args: argparse.Namespace, opt_cfg: dict, n: int) -> None:
    """Build the run's topology and optimizer for a stand-in model (one entry per robot, on a simulated
    network of n robots), so that the optimizer's own argument checks (lr > 0, μ ≥ 0, local_steps ≥ 1,
    and any option a newer optimizer adds) refuse a bad flag before any robot starts, with the same
    message. A topology the task builds itself is stood in for by the complete graph (no data yet)."""
    graph = None
    if args.algorithm != CENTRALIZED:
        graph = topo.complete(n) if args.topology in task.topologies else topo.from_name(args.topology, n, args.seed)
    build_optimizer([torch.nn.Parameter(torch.zeros(n, 1))], args.algorithm, opt_cfg, graph, SimNetwork(n),
                    args.link_failure, args.seed)


def describe_graph(graph) -> Optional[dict]:
    """The graph facts config.json records (None for a run without a graph)."""
    if graph is None:
        return None
    schedule = topo.as_schedule(graph)
    if schedule.time_varying:  # the graph of each round follows from the schedule; describe the first
        return {"time_varying": True, "schedule": repr(schedule), "round0": describe_graph(schedule(0))}
    graph = schedule(0)
    return {"nodes": graph.number_of_nodes(), "edges": sorted([sorted(e) for e in graph.edges()]),
            "algebraic_connectivity": topo.algebraic_connectivity(graph)}


def log_decay(lr: float, lr_final: Optional[float], rounds: int) -> Callable[[int], float]:
    """Factor for LambdaLR: lr_k = lr · (lr_final/lr)^(k/(K−1)), the paper code's 'log' schedule."""
    if lr_final is None or rounds <= 1:
        return lambda k: 1.0
    ratio = lr_final / lr
    return lambda k: ratio ** (min(k, rounds - 1) / (rounds - 1))
