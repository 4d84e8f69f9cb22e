"""What an example supplies to the runner: a `Task` (its flags, defaults and data) and, per process, a
`Robot` (model, loss, evaluation and the hooks the training loop calls)."""
from __future__ import annotations

import argparse
from dataclasses import dataclass, field
from typing import Callable, Dict, List, Optional

import torch

CENTRALIZED = "centralized"  # --algorithm of the pooled-data reference (one process, no communication)


@dataclass
class Robot:
    """What a task hands the runner for one robot (or, on the simulated backend, for the whole team)."""
    model: torch.nn.Module
    next_loss: Callable[[], torch.Tensor]         # loss on this robot's next minibatch
    evaluate: Callable[[], object]                # metrics dict (a simulated team: one dict per robot)
    describe: Dict[str, object] = field(default_factory=dict)  # data facts for config.json
    save: Optional[Callable[[int], dict]] = None  # robot i's state_dict (a simulated team holds them all)
    state: Optional[Callable[[], object]] = None    # data-order state for checkpoints (batch RNGs, positions)
    load_state: Optional[Callable[[object], None]] = None
    # Called with the round number before the round's first local step: streaming tasks move the robot
    # and refresh its data window here, RL tasks collect a rollout. Tying it to rounds (not to batches
    # drawn) gives every algorithm the same data at the same round.
    begin_round: Optional[Callable[[int], None]] = None
    # Called with the round number after the round's last local step (e.g. collect the next rollout
    # with the updated policy, so the evaluation that follows sees it).
    end_round: Optional[Callable[[int], None]] = None
    # Extra fields for each log row, called on the rank that writes the log (rank 0): values every
    # rank would agree on, e.g. environment steps, graph facts.
    log_fields: Optional[Callable[[], Dict[str, object]]] = None
    # Parameter groups for the optimizer (e.g. an actor and a critic with their own lr); default: all
    # of model.parameters() in one group.
    param_groups: Optional[List[dict]] = None
    # Writes the task's inputs into the run directory (rank 0, once), e.g. a generated floor plan.
    write_files: Optional[Callable[[str], None]] = None


class Task:
    """Subclass per example. It declares what it provides as class attributes (name, metrics, defaults,
    the topologies it builds itself); each method below stands on its own, whatever was called before.
    Bad input raises `cocol_dist.errors.UsageError`."""
    name = "task"
    metrics: tuple = ()                      # metric names evaluate() returns, the primary one first
    default_rounds: Optional[int] = 100       # None: the task derives it in configure()
    default_eval_every: Optional[int] = 20
    default_topology = "ring"
    higher_is_better = True                  # direction of the primary metric (for --stop-at)
    sim_batching = "loop"                    # measured faster than vmap for small CNNs on CPU
    topologies: Dict[str, str] = {}          # extra --topology choices this task builds: name -> help

    def add_arguments(self, group: argparse._ArgumentGroup) -> None:
        """Add the task's own flags to its group of the run's parser."""

    def instead_of_training(self, args: argparse.Namespace) -> Optional[str]:
        """When the flags ask for something other than training (e.g. rendering a saved run), do it and
        return the path it wrote; None (the default): train."""
        return None

    def configure(self, args: argparse.Namespace) -> None:
        """Adjust or check the parsed flags before the run starts (e.g. derive --rounds from a task's
        own budget flag)."""

    def check(self, args: argparse.Namespace, n: int) -> List[str]:
        """Check the flags against the team size n before any process group starts (no data loaded
        yet); return warnings for rank 0 to print (e.g. what a team of one means for the data split)."""
        return []

    def topology(self, cfg: dict, n: int):
        """The graph or `round -> graph` schedule of the --topology named in `topologies` (e.g. a disk
        graph of the robots' positions that moves with them), from the run's configuration alone."""
        raise NotImplementedError(f"the {self.name} task defines no topology {cfg['topology']!r}")

    def algorithm_defaults(self, algorithm: str) -> dict:
        """Optimizer keyword arguments for `algorithm` (lr, lr_final, local_steps, mu, ...)."""
        return {}

    def robot(self, cfg: dict, rank: int, n: int) -> Robot:
        """Robot `rank` of a team of n (centralized: the one process, with every robot's data)."""
        raise NotImplementedError(f"the {self.name} task defines no robot()")

    def team(self, cfg: dict, n: int, vectorize: bool = False) -> Robot:
        """All n robots in one process for the simulated network: a `StackedModel`, a loss that sums the
        robots' own losses, and an evaluate() returning one metrics dict per robot."""
        raise NotImplementedError(f"the {self.name} task has no simulated-network version")
