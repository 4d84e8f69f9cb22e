"""The run directory and what rank 0 shows while a run goes on.

    config.json        the run's full configuration, data description and graph (written once)
    log.jsonl          one row per evaluation, appended by rank 0 and flushed, never rewritten
    checkpoints/<robot>/round<r>.pt   model, optimizer, RNG and log position (--checkpoint-every)
    models/robot{i}.pt each robot's final model state_dict
"""
from __future__ import annotations

import json
import os
from typing import List, Optional

import torch

from ..errors import UsageError
from .flags import RESUMABLE_FLAGS
from .task import Task


class RunLog:
    """Rank 0's writer: config once, then one appended, flushed JSONL row per evaluation.
    On resume the log is cut back to the checkpoint's position, so no row is duplicated or lost."""

    def __init__(self, out_dir: str, config: dict, resume_offset: Optional[int] = None):
        self.out_dir = out_dir
        os.makedirs(os.path.join(out_dir, "models"), exist_ok=True)
        self.path = os.path.join(out_dir, "log.jsonl")
        config_path = os.path.join(out_dir, "config.json")
        if resume_offset is None and os.path.exists(self.path) and os.path.getsize(self.path) > 0:
            raise UsageError(f"{self.path} already holds a run; choose another --out or pass --resume")
        if resume_offset and os.path.exists(self.path):
            os.truncate(self.path, resume_offset)
        elif resume_offset is not None and os.path.exists(self.path):  # resumed before any checkpoint
            os.truncate(self.path, 0)
        if not resume_offset or not os.path.exists(config_path):
            with open(config_path, "w") as f:
                json.dump(config, f, indent=2, default=str)
        self._file = open(self.path, "a")

    def append(self, row: dict) -> None:
        self._file.write(json.dumps(row) + "\n")
        self._file.flush()

    def position(self) -> int:
        return self._file.tell()

    def close(self) -> None:
        self._file.close()


class Checkpoints:
    """checkpoints/<robot>/round<r>.pt, written atomically (write, then rename), the last two kept."""

    keep = 2

    def __init__(self, out_dir: str, name: str):
        self.dir = os.path.join(out_dir, "checkpoints", name)

    def rounds(self) -> List[int]:
        if not os.path.isdir(self.dir):
            return []
        return sorted(int(f[5:-3]) for f in os.listdir(self.dir) if f.startswith("round") and f.endswith(".pt"))

    def path(self, round_: int) -> str:
        return os.path.join(self.dir, f"round{round_}.pt")

    def save(self, round_: int, state: dict) -> None:
        os.makedirs(self.dir, exist_ok=True)
        tmp = self.path(round_) + ".tmp"
        torch.save(state, tmp)
        os.replace(tmp, self.path(round_))  # a crash mid-write leaves no half checkpoint behind
        for old in self.rounds()[:-self.keep]:
            os.remove(self.path(old))

    def load(self, round_: int, config: dict) -> dict:
        """The checkpoint of `round_`, refused unless it was written by a run of the same `config`
        (up to the flags that may change on resume)."""
        try:
            state = torch.load(self.path(round_), weights_only=False)  # our own file, not a peer's message
        except FileNotFoundError:
            raise UsageError(f"{self.path(round_)} is missing: the robots have no common checkpoint "
                             f"(available here: {self.rounds()})") from None
        mine, theirs = resumable_config(config), state["config"]
        if theirs != mine:
            diff = sorted(k for k in set(mine) | set(theirs) if mine.get(k) != theirs.get(k))
            raise UsageError(f"{self.path(round_)} was written by a run with another configuration "
                             f"(differs in: {', '.join(diff)}); use a new --out")
        return state


def resumable_config(cfg: dict) -> dict:
    """The part of a run's configuration its resumption must repeat (as JSON would store it)."""
    return json.loads(json.dumps({k: v for k, v in cfg.items() if k not in RESUMABLE_FLAGS}, default=str))


class Progress:
    """Rank 0's progress bar (tqdm, when installed and wanted), or one printed line per evaluation."""

    def __init__(self, total: int, enabled: bool):
        self.bar = None
        if enabled:
            try:
                from tqdm import tqdm
                self.bar = tqdm(total=total, unit="round", dynamic_ncols=True)
            except ImportError:  # tqdm is an optional extra: fall back to one line per evaluation
                self.bar = None

    def update(self, n: int) -> None:
        if self.bar is not None:
            self.bar.update(n)

    def show(self, row: dict, primary: str) -> None:
        text = f"{primary} {row[primary + '_mean']:.4f}  {row['bytes'] / 1e6:.1f} MB"
        if self.bar is not None:
            self.bar.set_postfix_str(text)
        else:
            print(f"round {row['round']:5d}  {text}", flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def final_summary(row: dict, task: Task) -> str:
    """The figures a run is for, from its last log row: the primary metric over the robots' final
    models (mean and worst robot) and the megabytes all robots sent."""
    primary = task.metrics[0]
    values = row["robots"][primary]
    worst = "min" if task.higher_is_better else "max"
    metric = (f"{primary} {row[primary + '_mean']:.4f}" if len(values) == 1 else
              f"{primary} mean {row[primary + '_mean']:.4f}, {worst} {row[f'{primary}_{worst}']:.4f} "
              f"over {len(values)} robots")
    return (f"round {row['round']}, {metric}; {row['bytes'] / 1e6:.2f} MB sent by all robots "
            f"(+ {row['monitor_bytes'] / 1e6:.2f} MB of monitoring)")
