"""Run directories: reading one (config.json and log.jsonl) into a Run, the metrics it logs, and grouping runs
that differ only by seed."""
from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

from ..training.flags import NOT_DISTINGUISHING
from .axes import TIME, TIME_AXES, X_AXES, time_axis
from .errors import ReportError, ReportWarning

CONFIG = "config.json"
LOG = "log.jsonl"
SEED_KEY = "seed"
CENTRALIZED = "centralized"  # config["algorithm"] of a centralized run (cocol_dist.runner.CENTRALIZED)
# Config keys that do not make two runs different experiments: the seed itself, the flags that do not change
# results (one declaration, cocol_dist.training.flags, shared with resume), and descriptions that follow from
# the seed (random graph, data shards) or the machine.
_NOT_DISTINGUISHING = NOT_DISTINGUISHING | {SEED_KEY}

PathLike = Union[str, "os.PathLike[str]"]


@dataclass
class Run:
    path: Path
    label: str
    config: dict
    rows: List[dict] = field(default_factory=list)

    def series(self, metric: str, x: str = "round"):
        """(x, mean, min, max) arrays over the rows that have both x and ``metric``_mean; x="time" is the run's
        time_axis (empty arrays when it has none)."""
        xs, means, los, his = [], [], [], []
        key = self.x_key(x)
        for row in self.rows if key is not None else []:
            if key not in row or f"{metric}_mean" not in row:
                continue
            xv, mean = _num(row[key]), _num(row[f"{metric}_mean"])
            lo, hi = _num(row.get(f"{metric}_min")), _num(row.get(f"{metric}_max"))
            if math.isnan(lo) or math.isnan(hi):
                per_robot = np.asarray([_num(v) for v in (row.get("robots") or {}).get(metric) or []], dtype=float)
                if per_robot.size and not np.all(np.isnan(per_robot)):
                    lo, hi = float(np.nanmin(per_robot)), float(np.nanmax(per_robot))
            xs.append(xv)
            means.append(mean)
            los.append(lo)
            his.append(hi)
        return tuple(np.asarray(a, dtype=float) for a in (xs, means, los, his))

    @property
    def time_axis(self) -> Optional[str]:
        """What x="time" means for this run: ``simulated_time`` where its rows have it (simulated network with a
        link model), else ``training_time`` (wall time less evaluation), else ``wall_time``; None for none."""
        return time_axis(self.rows)

    def x_key(self, x: str) -> Optional[str]:
        """The log key that x axis x reads in this run's rows: x itself, or for "time" the run's time_axis."""
        return self.time_axis if x == TIME else x

    def logs(self, x: str) -> bool:
        """Whether some row has x axis x."""
        key = self.x_key(x)
        return key is not None and any(key in row for row in self.rows)

    @property
    def centralized(self) -> bool:
        """One model trained on the pooled data: the run's config.json records ``algorithm`` "centralized".
        (A decentralized run that logged no bytes, e.g. one robot alone or no rows yet, is not one.) Only a config
        without ``algorithm``, from before the runner recorded it, falls back to the old guess: no algorithm
        traffic (bytes 0 or absent) in any row."""
        if "algorithm" in self.config:
            return self.config["algorithm"] == CENTRALIZED
        return all(not _num(row.get("bytes", 0)) for row in self.rows)


def _num(v) -> float:
    try:
        return float(v) if v is not None else math.nan
    except (TypeError, ValueError):
        return math.nan


def _default_label(path: Path, config: dict) -> str:
    if config.get("label"):
        return str(config["label"])
    if config.get("algorithm"):
        robots = config.get("robots")
        return f"{config['algorithm']} ({robots} robots)" if isinstance(robots, int) and robots > 1 \
            else str(config["algorithm"])
    return path.name or str(path)


def load_run(path: PathLike) -> Run:
    """Read a run directory (or its log.jsonl). Raises ReportError with a one-line message when it is missing or
    unreadable; a truncated last log line (run stopped early) is dropped with a ReportWarning."""
    path = Path(path)
    if path.is_file() and path.name == LOG:
        path = path.parent
    if not path.exists():
        raise ReportError(f"run directory {path} does not exist")
    if not path.is_dir():
        raise ReportError(f"{path} is not a run directory")
    config_path, log_path = path / CONFIG, path / LOG
    if not config_path.is_file():
        raise ReportError(f"run directory {path} has no {CONFIG}")
    if not log_path.is_file():
        raise ReportError(f"run directory {path} has no {LOG}")
    try:
        config = json.loads(config_path.read_text(encoding="utf-8"))
    except (ValueError, UnicodeDecodeError) as e:
        raise ReportError(f"{config_path}: not valid JSON ({_one_line(e)})") from None
    if not isinstance(config, dict):
        raise ReportError(f"{config_path}: expected a JSON object, got {type(config).__name__}")

    lines = [(i + 1, raw) for i, raw in enumerate(log_path.read_bytes().split(b"\n")) if raw.strip()]
    rows = []
    for k, (lineno, raw) in enumerate(lines):
        try:
            row = json.loads(raw.decode("utf-8"))
        except (ValueError, UnicodeDecodeError) as e:
            if k == len(lines) - 1:
                warnings.warn(f"{log_path}:{lineno}: ignoring incomplete last line (run stopped early?)",
                              ReportWarning, stacklevel=2)
                break
            raise ReportError(f"{log_path}:{lineno}: not valid JSON ({_one_line(e)})") from None
        if not isinstance(row, dict):
            raise ReportError(f"{log_path}:{lineno}: expected a JSON object, got {type(row).__name__}")
        rows.append(row)
    if not rows:
        raise ReportError(f"{log_path} is empty (no evaluations logged)" if not lines
                          else f"{log_path} has no complete evaluations")
    return Run(path=path, label=_default_label(path, config), config=config, rows=rows)


def _one_line(e: Exception) -> str:
    return " ".join(str(e).split())


def _as_runs(runs) -> List[Run]:
    if isinstance(runs, (Run, str, os.PathLike)):
        runs = [runs]
    runs = [r if isinstance(r, Run) else load_run(r) for r in runs]
    if not runs:
        raise ReportError("no runs given")
    return runs


def _labels(runs: Sequence[Run]) -> List[str]:
    """Run labels, made unique by appending the directory name where two runs share one."""
    labels = [r.label for r in runs]
    return [f"{lab} [{r.path.name}]" if labels.count(lab) > 1 else lab for lab, r in zip(labels, runs)]


def _experiment(run: Run) -> str:
    """The run's config without the keys that do not tell experiments apart (seed, bookkeeping), canonical JSON."""
    return json.dumps({k: v for k, v in run.config.items() if k not in _NOT_DISTINGUISHING}, sort_keys=True,
                      default=str)


def _short(v, width: int = 24) -> str:
    text = json.dumps(v, sort_keys=True, default=str) if not isinstance(v, str) else v
    return text if len(text) <= width else text[: width - 1] + "…"


def group_runs(runs) -> List[tuple]:
    """Runs grouped by seed: [(label, [Run, ...]), ...] in order of first appearance.

    Runs are one group when they have the same label (config ``label``, else the one load_run assigns) and the
    same config apart from ``seed`` and keys that do not make a different experiment (out, resume, eval_every,
    stop_at, checkpoint_every, timeout, data_dir, download, no_progress, and the graph/data/versions
    descriptions, which follow from the seed or the machine), and their seeds are all given and distinct.
    Otherwise (e.g. two runs with the same seed, or no seed in the config) each such run is a group of its own.
    Labels are made unique: a single run sharing its label with another group gets its directory name appended
    (as plots have always done), a group of several runs the config keys in which it differs, e.g.
    ``cocol [lr=0.01]``. Accepts Run objects or run directories."""
    runs = _as_runs(runs)
    buckets: Dict[tuple, List[Run]] = {}
    for run in runs:
        buckets.setdefault((run.label, _experiment(run)), []).append(run)
    groups = []  # (label, experiment key, runs)
    for (label, key), members in buckets.items():
        seeds = [m.config.get(SEED_KEY) for m in members]
        distinct = (all(sd is not None for sd in seeds)
                    and len({json.dumps(sd, default=str) for sd in seeds}) == len(seeds))
        if len(members) > 1 and distinct:
            groups.append((label, key, members))
        else:
            groups.extend((label, key, [m]) for m in members)
    # groups appear where their first run does
    order = {id(r): i for i, r in enumerate(runs)}
    groups.sort(key=lambda g: order[id(g[2][0])])

    labels = [g[0] for g in groups]
    out = []
    for label, key, members in groups:
        if labels.count(label) > 1:
            if len(members) == 1:
                label = f"{label} [{members[0].path.name}]"
            else:
                others = [json.loads(k) for lab, k, _ in groups if lab == label]
                mine = json.loads(key)
                missing = object()
                diff = sorted(k for k in {k for c in others for k in c}
                              if len({json.dumps(c.get(k, missing), default=str) for c in others}) > 1)
                label = f"{label} [" + (", ".join(f"{k}={_short(mine[k]) if k in mine else 'unset'}"
                                                   for k in diff[:3]) if diff else
                                        ", ".join(m.path.name for m in members)) + "]"
        out.append((label, members))
    return out


def _metric_name(metric: str) -> str:
    return metric[: -len("_mean")] if metric.endswith("_mean") else metric


def metrics_of(run: Run) -> List[str]:
    """Metric names logged by a run (keys ``M_mean``), in order of first appearance."""
    seen: Dict[str, None] = {}
    for row in run.rows:
        for key in row:
            if key.endswith("_mean") and len(key) > len("_mean"):
                seen.setdefault(key[: -len("_mean")], None)
    return list(seen)


def _check_metric(runs: Sequence[Run], metric: str):
    if not any(f"{metric}_mean" in row for r in runs for row in r.rows):
        available = sorted({m for r in runs for m in metrics_of(r)})
        raise ReportError(f"metric {metric!r} is in no run (available: {', '.join(available) or 'none'})")


def _check_x_logged(runs: Sequence[Run], x: str):
    """A ReportError naming the logs and what they do log when no run has a row with x axis x."""
    if any(r.logs(x) for r in runs):
        return
    logged = [a for a in X_AXES if any(r.logs(a) for r in runs)]
    where = str(runs[0].path / LOG) if len(runs) == 1 else f"{len(runs)} runs ({runs[0].path / LOG}, ...)"
    what = ", ".join(TIME_AXES[:-1]) + f" or {TIME_AXES[-1]}" if x == TIME else x
    raise ReportError(f"x axis {x!r} is in no run: {where} log no {what} (axes logged: {', '.join(logged) or 'none'})")


def default_higher_is_better(metric: str) -> bool:
    """True unless the metric name contains loss, mse or error."""
    name = metric.lower()
    return not any(word in name for word in ("loss", "mse", "error"))
