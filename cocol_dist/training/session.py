"""One run of a task: setup (team, robot, optimizer, run directory, resume), then the training loop with
its evaluations and checkpoints. `run` is the library call; `main` the entry point of example scripts.

Log row: round, steps and gradient_evaluations (per robot), bytes / payload_bytes / monitor_bytes
(cumulative, summed over all robots), the time fields of `cocol_dist.timing` (wall_time at the
evaluation's start, evaluation_seconds, training_time, compute_seconds and communication_seconds per
robot, and with a link model simulated_time / simulated_times), consensus_error (unless
--no-consensus-error), robots{metric: [per robot]} and <metric>_mean / _min / _max, plus the task's own
fields. Evaluation happens before the round with that number runs (as in the paper's code), plus once
after the last round.
"""
from __future__ import annotations

import argparse
import os
import platform
import random
import sys
import time
from typing import List, Optional

import numpy as np
import torch

from .. import runtime
from ..errors import UsageError
from ..timing import RunTimer
from .backends import join_team
from .flags import build_parser, check_flags, default_label, launch_rank, link_models, optimizer_config
from .metrics import gather_evaluation
from .optimizers import build_optimizer, describe_graph, log_decay, run_graph
from .records import Checkpoints, Progress, RunLog, final_summary, resumable_config
from .task import Task

USAGE_EXIT = 2  # exit code of every rank for bad input (flags, data, run directory), as argparse uses


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed % 2 ** 32)
    torch.manual_seed(seed)


class Session:
    """One run of a task. The optimizer keeps the counters (round, steps, gradient evaluations) and
    the backend hides where the robots live, so the loop below is the same for every algorithm
    (centralized included) and both backends."""

    def __init__(self, task: Task, args: argparse.Namespace):
        self.task, self.args = task, args
        task.configure(args)
        warnings = check_flags(task, args)  # before the group starts: bad flags stop every rank at once
        opt_cfg = optimizer_config(task, args)
        self.backend = join_team(args)
        self.rank, self.n = self.backend.rank, self.backend.n
        if self.rank == 0:
            for warning in warnings:
                print(warning, file=sys.stderr, flush=True)
        self.cfg = {"task": task.name, **vars(args), "optimizer": dict(opt_cfg), "world_size": self.n,
                    "robots": self.n}
        seed_everything(args.seed)  # same seed on every rank: identical θ⁰ everywhere, as in the paper
        self.robot = self.backend.together(lambda: self.backend.robot(task, self.cfg))
        self.model = self.robot.model
        self.backend.together(lambda: self._build_optimizer(opt_cfg))
        self.cfg.update(data=self.robot.describe, versions={"torch": torch.__version__,
                                                            "python": platform.python_version()},
                        parameters=sum(p.numel() for p in self.model.parameters()) // self.backend.models_here,
                        label=default_label(task, args))
        # every rank must name the same run directory: rank 0's clock decides
        stamp = time.strftime("%Y%m%d-%H%M%S", time.localtime(self.backend.agree(int(time.time()))))
        self.out_dir = args.out or os.path.join("runs", f"{task.name}-{args.algorithm}-{stamp}")
        self.checkpoints = Checkpoints(self.out_dir, self.backend.checkpoint_name)
        self.elapsed_before = 0.0
        self.timer = RunTimer(self.backend.models_here, link_models(args), args.compute_time)
        if self.timer.clocks:
            self.cfg["links"] = [clock.model.describe() for clock in self.timer.clocks.values()]
        resume_offset = self.backend.together(self._resume) if args.resume else None
        self.log: Optional[RunLog] = None  # rank 0 writes the log and shows the progress
        self.progress: Optional[Progress] = None
        self.backend.together(lambda: self._open_log(resume_offset))
        if self.rank == 0:
            self.progress = Progress(args.rounds, enabled=not args.no_progress)
            self.progress.update(self.round)
            print(f"[{task.name}] {args.algorithm}, {self.n} robot(s), {self.cfg['parameters']} parameters; data: "
                  f"{self.robot.describe.get('source', '')}; run dir: {self.out_dir}"
                  + (f"; resumed at round {self.round}" if self.round else ""), flush=True)
        self.start = time.perf_counter() - self.elapsed_before

    # -- the optimizer's counters are the run's --------------------------------------------------------
    @property
    def round(self) -> int:
        return self.opt.round

    @property
    def steps(self) -> int:
        return self.opt.steps

    @property
    def gradients(self) -> int:
        return self.opt.gradient_evaluations

    # -- setup ---------------------------------------------------------------------------------------
    def _build_optimizer(self, opt_cfg: dict) -> None:
        args = self.args
        try:
            self.graph = run_graph(self.task, self.cfg, self.n)
            params = (self.model.parameters() if self.robot.param_groups is None
                      else [dict(g) for g in self.robot.param_groups])
            self.opt, resolved = build_optimizer(params, args.algorithm, opt_cfg, self.graph, self.backend.network(),
                                                 args.link_failure, args.seed)
        except UsageError:
            raise
        except (ValueError, TypeError) as exc:  # TopologyError, and the optimizer's own argument errors
            raise UsageError(str(exc)) from None
        lr_final = opt_cfg.get("lr_final")
        self.schedule = torch.optim.lr_scheduler.LambdaLR(self.opt, log_decay(opt_cfg["lr"], lr_final, args.rounds))
        self.cfg["optimizer"].update(lr_final=lr_final, **resolved)  # what the defaults resolved to
        self.cfg["graph"] = describe_graph(self.graph)

    def _open_log(self, resume_offset: Optional[int]) -> None:
        if self.rank == 0:
            self.log = RunLog(self.out_dir, self.cfg, resume_offset)
            if self.robot.write_files is not None:
                self.robot.write_files(self.out_dir)

    # -- checkpoints ---------------------------------------------------------------------------------
    def _state(self) -> dict:
        return {"config": resumable_config(self.cfg), "elapsed": time.perf_counter() - self.start,
                "model": self.model.state_dict(), "optimizer": self.opt.state_dict(),
                "schedule": self.schedule.state_dict(),
                "rng": {"torch": torch.get_rng_state(), "numpy": np.random.get_state(), "python": random.getstate()},
                "task": self.robot.state() if self.robot.state else None, "timer": self.timer.state_dict(),
                "log_offset": self.log.position() if self.log is not None else None}

    def _resume(self) -> Optional[int]:
        """Load the last checkpoint every robot has; returns rank 0's log position (None: fresh start)."""
        mine = self.checkpoints.rounds()
        common = self.backend.common_round(mine[-1] if mine else -1)
        if common < 0:
            return 0 if self.rank == 0 else None  # nothing saved yet: start over, cutting any partial log
        state = self.checkpoints.load(common, self.cfg)
        self.model.load_state_dict(state["model"])
        self.opt.load_state_dict(state["optimizer"])  # with it the round, steps and gradient counters
        self.schedule.load_state_dict(state["schedule"])
        torch.set_rng_state(state["rng"]["torch"])
        np.random.set_state(state["rng"]["numpy"])
        random.setstate(state["rng"]["python"])
        if self.robot.load_state and state["task"] is not None:
            self.robot.load_state(state["task"])
        if "timer" in state:  # checkpoints before the timer existed resume with the time counters at 0
            self.timer.load_state_dict(state["timer"])
        self.elapsed_before = state["elapsed"]
        return state["log_offset"]

    # -- evaluation and training ---------------------------------------------------------------------
    def evaluate(self) -> bool:
        """Log one row (rank 0); True when --stop-at is reached (the same answer on every rank)."""
        wall_time = time.perf_counter() - self.start  # before this evaluation: its cost is not training
        with self.timer.evaluating():
            return self._evaluate(wall_time)

    def _evaluate(self, wall_time: float) -> bool:
        task = self.task
        self.model.eval()
        with torch.no_grad():
            metrics = self.robot.evaluate()
        self.model.train()
        figures = gather_evaluation(metrics, task.metrics, self.opt, self.timer.compute_seconds,
                                    self.args.consensus_error)
        if figures is None:  # not rank 0: learn rank 0's verdict on --stop-at
            return bool(self.backend.agree(0))
        row = {"round": self.round, "steps": self.steps, "gradient_evaluations": self.gradients,
               **self.timer.fields(wall_time, {k: figures.pop(k) for k in ("compute_seconds",
                                                                            "communication_seconds")}),
               **figures}
        if self.robot.log_fields is not None:
            row.update(self.robot.log_fields())
        assert self.log is not None and self.progress is not None  # rank 0: the others returned above
        self.log.append(row)
        self.last_row = row
        self.progress.show(row, task.metrics[0])
        reached = False
        if self.args.stop_at is not None:
            mean = row[f"{task.metrics[0]}_mean"]
            reached = mean >= self.args.stop_at if task.higher_is_better else mean <= self.args.stop_at
        return bool(self.backend.agree(int(reached)))

    def closure(self):
        self.opt.zero_grad()
        loss = self.robot.next_loss()
        if not torch.isfinite(loss):
            raise FloatingPointError(f"rank {self.rank}, round {self.round}: training loss is {float(loss.detach())}")
        loss.backward()
        return loss

    def train_round(self) -> None:
        """One communication round: the algorithm's local steps (centralized: its `local_steps`, default 1)."""
        round_ = self.round
        if self.robot.begin_round is not None:
            self.robot.begin_round(round_)
        with self.timer.training_round(self.opt):  # local steps and, for a team, its exchanges
            while True:
                self.opt.step(self.closure)  # the closure draws the next minibatch; CoCoL's fresh mode calls it again
                if self.opt.round_completed:
                    break
        if self.robot.end_round is not None:
            self.robot.end_round(round_)
        self.schedule.step()
        if self.progress is not None:
            self.progress.update(1)

    def run(self) -> str:
        args, resumed_at = self.args, self.round
        stopped = False
        while self.round < args.rounds:
            if self.round % args.eval_every == 0 and not (self.round == resumed_at and resumed_at > 0):
                if self.evaluate():
                    stopped = True
                    break
            if args.checkpoint_every and self.round % args.checkpoint_every == 0 and self.round > resumed_at:
                self.checkpoints.save(self.round, self._state())
            self.train_round()
        if not stopped:
            self.evaluate()
        self._finish()
        return self.out_dir

    def _finish(self) -> None:
        models_dir = os.path.join(self.out_dir, "models")
        os.makedirs(models_dir, exist_ok=True)
        self.backend.save_models(self.robot, models_dir)
        if self.rank == 0:
            assert self.log is not None and self.progress is not None
            self.progress.close()
            self.log.close()
            print(f"[{self.task.name}] done in {time.perf_counter() - self.start:.1f} s: "
                  f"{final_summary(self.last_row, self.task)}; log: {self.log.path}", flush=True)
        self.backend.leave()


def run(task: Task, argv: Optional[List[str]] = None) -> str:
    """Parse flags, train, log. Returns the run directory (or what the task wrote instead of training,
    e.g. a video). Bad input raises `cocol_dist.errors.UsageError`."""
    args = build_parser(task).parse_args(argv)
    done = task.instead_of_training(args)
    return done if done is not None else Session(task, args).run()


def main(task: Task, argv: Optional[List[str]] = None) -> str:
    """Entry point of an example script: `run`, with its errors turned into exit codes.

    Bad input (flags, checked before any process group starts; data, checkpoints and the run
    directory, which every rank learns of together) prints one line on rank 0 only and ends every
    rank with exit code 2, the usage error code. A fault during training (a neighbour that stops
    answering, a wrong message, a non-finite value) prints one line on the robot it hit, naming its
    rank and round, and exits 1. Anything else keeps its traceback."""
    from ..network import CommunicationError
    try:
        args = build_parser(task).parse_args(argv)
        done = task.instead_of_training(args)
        if done is not None:
            return done
        session = Session(task, args)
    except UsageError as exc:
        if launch_rank() == 0:
            print(f"error: {exc}", file=sys.stderr, flush=True)
        runtime.shutdown()  # after a setup error every rank is here: leave the group together
        raise SystemExit(USAGE_EXIT) from None
    try:
        return session.run()
    except (CommunicationError, FloatingPointError) as exc:
        print(f"error: {type(exc).__name__}: {exc}", file=sys.stderr, flush=True)
        raise SystemExit(1) from None
