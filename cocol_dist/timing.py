"""Where a run's time goes: local steps, exchanges and evaluation, and the simulated time over a link model.

`RunTimer` is the runner's one place for time. It measures each training round (its local steps, minus
the time spent inside exchanges, is the robots' compute) and each evaluation (our instrumentation, not
part of training: `training_time` leaves it out), and, on the simulated network with link models, feeds
every round's per-edge bytes and compute into one `TeamClock` per link.
"""
from __future__ import annotations

import contextlib
import time
from typing import Any, Dict, Iterator, List, Mapping, Optional, Sequence

from .links import LinkModel, TeamClock, rate_label
from .network import ALGORITHM

# log fields measured with a clock: they differ between two otherwise identical runs
TIME_FIELDS = ("wall_time", "evaluation_seconds", "training_time", "compute_seconds", "communication_seconds",
               "simulated_time", "simulated_times")


class RunTimer:
    """Cumulative compute, communication and evaluation seconds of this process's robots; simulated time.

    `links`: link models (the first is the run's `simulated_time`, all of them are logged by label in
    `simulated_times`); only for the simulated network, where one process holds the whole team."""

    def __init__(self, robots: int, links: Sequence[LinkModel] = (), compute_time: Optional[float] = None):
        self.robots = robots
        self.compute_time = compute_time          # per robot and round; None: measured
        self.clocks: Dict[str, TeamClock] = {}
        for model in links:
            label = rate_label(model.default.rate)
            self.clocks[label if label not in self.clocks else f"{label}#{len(self.clocks)}"] = TeamClock(model, robots)
        self.compute_seconds = 0.0                # per robot (the team's mean on the simulated network)
        self.evaluation_seconds = 0.0
        self._sent: List[Dict[int, int]] = [{} for _ in range(robots)]
        self._messages = [0] * robots

    @contextlib.contextmanager
    def evaluating(self) -> Iterator[None]:
        started = time.perf_counter()
        try:
            yield
        finally:
            self.evaluation_seconds += time.perf_counter() - started

    @contextlib.contextmanager
    def training_round(self, optimizer: Any) -> Iterator[None]:
        """Time one round of `optimizer` (a DecentralizedOptimizer or a centralized stand-in with `stats()`)."""
        comm_before = self._communication(optimizer)
        started = time.perf_counter()
        yield
        elapsed = time.perf_counter() - started
        local = max(0.0, elapsed - (self._communication(optimizer) - comm_before))
        # one process computes for all its robots one after another (or batched): each robot's share
        per_robot = local / self.robots
        self.compute_seconds += per_robot
        if self.clocks:
            sent, exchanges = self._round_traffic(optimizer)
            compute = [self.compute_time if self.compute_time is not None else per_robot] * self.robots
            for clock in self.clocks.values():
                clock.advance(compute, sent, exchanges)

    @staticmethod
    def _communication(optimizer: Any) -> float:
        return float(optimizer.stats()["communication_seconds"])

    def _round_traffic(self, optimizer: Any):
        """Per robot, the algorithm bytes handed to each neighbour since the last round; and the round's
        number of sequential exchanges (messages per neighbour)."""
        sent: List[Dict[int, int]] = []
        exchanges = 1
        for i, c in enumerate(optimizer.counter.robots):  # one ByteCounter per robot of this process
            now = dict(c.sent_to[ALGORITHM])
            delta = {j: b - self._sent[i].get(j, 0) for j, b in now.items() if b > self._sent[i].get(j, 0)}
            messages = c.messages_sent[ALGORITHM] - self._messages[i]
            if delta:
                exchanges = max(exchanges, round(messages / len(delta)))
            self._sent[i], self._messages[i] = now, c.messages_sent[ALGORITHM]
            sent.append(delta)
        return sent, exchanges

    @property
    def simulated_time(self) -> Optional[float]:
        return next(iter(self.clocks.values())).time if self.clocks else None

    def fields(self, wall_time: float, robot_seconds: Optional[Mapping[str, float]] = None) -> dict:
        """The log row's time fields. `robot_seconds`: compute/communication seconds averaged over the
        team (gathered from every process); default: this process's own."""
        out: Dict[str, Any] = {"wall_time": wall_time, "evaluation_seconds": self.evaluation_seconds,
               "training_time": wall_time - self.evaluation_seconds, "compute_seconds": self.compute_seconds}
        if robot_seconds:
            out.update(robot_seconds)
        if self.clocks:
            out["simulated_time"] = self.simulated_time
            out["simulated_times"] = {label: clock.time for label, clock in self.clocks.items()}
        return out

    def state_dict(self) -> dict:
        return {"compute_seconds": self.compute_seconds, "evaluation_seconds": self.evaluation_seconds,
                "clocks": {label: clock.state_dict() for label, clock in self.clocks.items()},
                "sent": [{str(j): b for j, b in s.items()} for s in self._sent], "messages": list(self._messages)}

    def load_state_dict(self, state: dict) -> None:
        self.compute_seconds = float(state["compute_seconds"])
        self.evaluation_seconds = float(state["evaluation_seconds"])
        saved = state.get("clocks", {})
        if sorted(saved) != sorted(self.clocks):
            raise ValueError(f"the checkpoint was written with link model(s) {sorted(saved) or 'none'}, this run "
                             f"has {sorted(self.clocks) or 'none'}")
        for label, clock in self.clocks.items():
            clock.load_state_dict(saved[label])
        self._sent = [{int(j): int(b) for j, b in s.items()} for s in state["sent"]]
        self._messages = [int(m) for m in state["messages"]]
