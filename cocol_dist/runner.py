"""One runner for every example: `run(task, argv)` trains a `Task` from its command line (flags,
seeding, the training loop, evaluation cadence, the JSONL log, checkpoints, progress and final models);
`main(task)` is the same for a script, with bad input turned into one line and exit code 2.

The pieces live in `cocol_dist.training` (one module per job, docs/design.md#the-runner); this module
gathers the names examples, tests and benchmarks use.
"""
from __future__ import annotations

from .errors import UsageError
from .training.backends import GlooBackend, SimulatedBackend, join_team
from .training.flags import (FLAG_CHANGES_RESULTS, NOT_DISTINGUISHING, OPTIMIZER_FLAGS, RESUMABLE_FLAGS,
                             ArgumentParser, HelpFormatter, build_parser, check_flags, launch_rank, launch_world_size,
                             optimizer_config, team_size)
from .training.metrics import consensus_error, gather_evaluation, summarize
from .training.optimizers import CentralizedOptimizer, build_optimizer, describe_graph, log_decay
from .training.records import Checkpoints, Progress, RunLog, final_summary, resumable_config
from .training.session import USAGE_EXIT, Session, main, run, seed_everything
from .training.task import CENTRALIZED, Robot, Task

__all__ = ["ArgumentParser", "CENTRALIZED", "CentralizedOptimizer", "Checkpoints", "FLAG_CHANGES_RESULTS",
           "GlooBackend", "HelpFormatter", "NOT_DISTINGUISHING", "OPTIMIZER_FLAGS", "Progress", "RESUMABLE_FLAGS",
           "Robot", "RunLog", "Session", "SimulatedBackend", "Task", "USAGE_EXIT", "UsageError",
           "build_optimizer", "build_parser", "check_flags", "consensus_error", "describe_graph", "final_summary",
           "gather_evaluation", "join_team", "launch_rank", "launch_world_size", "log_decay", "main",
           "optimizer_config", "resumable_config", "run", "seed_everything", "summarize",
           "team_size"]
