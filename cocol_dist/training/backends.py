"""Where a run's robots live: one gloo process each (`GlooBackend`) or all of them in this process
(`SimulatedBackend`). Everything that differs between the two is behind this one object: joining the
team, building the robot(s), the network, agreeing across ranks during setup, and saving the models."""
from __future__ import annotations

import argparse
import os
from typing import Callable, Optional, Union

import torch

from .. import runtime
from ..errors import UsageError
from ..simnet import SimNetwork
from .task import Robot, Task


class GlooBackend:
    """One robot per process, in torchrun's process group (a centralized run: a group of one)."""

    simulated = False

    def __init__(self, args: argparse.Namespace):
        runtime.init(timeout=args.timeout, threads=args.threads or 1)
        self.rank, self.n = runtime.rank(), runtime.world_size()
        self.checkpoint_name = f"robot{self.rank}"
        self.models_here = 1  # models this process holds

    def robot(self, task: Task, cfg: dict) -> Robot:
        return task.robot(cfg, self.rank, self.n)

    def network(self):
        return None  # the optimizer's default: the process group's network

    def together(self, step: Callable):
        """Run a setup step on every rank and let all of them learn whether it failed anywhere. A
        UsageError on some rank (missing data, a checkpoint of another run) stops every rank with the
        message of the lowest failing rank: the team ends at once with one line, instead of the others
        waiting for a robot that has left. Another exception is re-raised where it happened (with its
        traceback); the other ranks stop with a line naming that rank."""
        message, result = "", None
        error: Optional[Exception] = None
        try:
            result = step()
        except UsageError as exc:
            message, error = str(exc), exc
        except Exception as exc:
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            message, error = f"rank {self.rank} failed during setup: {type(exc).__name__}: {first_line}", exc
        if self.n == 1:
            if error is not None:
                raise error
            return result
        first = runtime.allreduce_min_int(self.rank if error is not None else self.n)
        if first == self.n:
            return result
        if self.rank == first and error is not None and not isinstance(error, UsageError):
            _broadcast_text(message, first)
            raise error
        raise UsageError(_broadcast_text(message if self.rank == first else "", first)) from None

    def agree(self, value: int) -> int:
        """Rank 0's value on every rank."""
        return runtime.broadcast_int(value)

    def common_round(self, latest: int) -> int:
        """The latest checkpoint round every robot has."""
        return runtime.allreduce_min_int(latest)

    def save_models(self, robot: Robot, models_dir: str) -> None:
        torch.save(robot.model.state_dict(), os.path.join(models_dir, f"robot{self.rank}.pt"))

    def leave(self) -> None:
        runtime.shutdown()


class SimulatedBackend:
    """The whole team in this process, on a simulated network (`SimNetwork`): rank 0 of n."""

    simulated = True

    def __init__(self, args: argparse.Namespace):
        self.rank, self.n = 0, args.robots
        if args.threads:
            torch.set_num_threads(args.threads)
        self.checkpoint_name = "team"
        self.models_here = self.n

    def robot(self, task: Task, cfg: dict) -> Robot:
        return task.team(cfg, self.n, vectorize=cfg["sim_batching"] == "vmap")

    def network(self):
        return SimNetwork(self.n)

    def together(self, step: Callable):
        return step()

    def agree(self, value: int) -> int:
        return value

    def common_round(self, latest: int) -> int:
        return latest

    def save_models(self, robot: Robot, models_dir: str) -> None:
        assert robot.save is not None, "a simulated team's Robot must define save(i)"
        for i in range(self.n):
            torch.save(robot.save(i), os.path.join(models_dir, f"robot{i}.pt"))

    def leave(self) -> None:
        pass


Backend = Union[GlooBackend, SimulatedBackend]


def join_team(args: argparse.Namespace) -> Backend:
    """The backend --backend names, with this process joined to its team."""
    return SimulatedBackend(args) if args.backend == "sim" else GlooBackend(args)


def _broadcast_text(text: str, src: int) -> str:
    """Rank src's text on every rank, as raw UTF-8 bytes (nothing received from a peer is unpickled)."""
    import torch.distributed as dist
    size = runtime.broadcast_int(len(text.encode()), src)
    if size == 0:
        return ""
    buf = torch.zeros(size, dtype=torch.uint8)
    if dist.get_rank() == src:
        buf.copy_(torch.frombuffer(bytearray(text.encode()), dtype=torch.uint8))
    dist.broadcast(buf, src)
    return bytes(buf.tolist()).decode(errors="replace")

