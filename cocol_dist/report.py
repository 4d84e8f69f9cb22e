"""Plots and tables from training runs: metric vs rounds, bandwidth and environment steps, rounds/MB to reach
thresholds, with runs that differ only by seed drawn as one line (mean over seeds, band min..max over seeds).

A run is a directory written by the training runner, holding

* ``config.json``: a JSON object; ``label`` (legend name), ``algorithm``, ``task`` and ``robots`` are used here;
* ``log.jsonl``: one JSON object per evaluation, appended as training goes, e.g.
  ``{"round": 20, "steps": 40, "gradient_evaluations": 40, "bytes": 9123456, "accuracy_mean": 0.5,
  "accuracy_min": 0.1, "accuracy_max": 0.9, "robots": {"accuracy": [...]}, ...}``. ``bytes`` is the
  cumulative algorithm traffic summed over all robots; every metric M has ``M_mean``/``M_min``/``M_max``.
  A run stopped early may end in a partial line: it is ignored with a warning.

Reinforcement-learning runs also log ``env_steps`` (cumulative environment steps) in each row; report() then
adds a plot against it and an env-steps column to the threshold table.

Seeds: runs with the same label whose configs differ only by ``seed`` (and bookkeeping such as ``out``, the
seeded graph and data descriptions; see group_runs) form a *group*. With ``band="auto"`` (the default) a group
of two or more runs is drawn as one line, the mean over seeds of each run's ``M_mean``, with a min..max band over
seeds; a run alone in its group is drawn as before, band min..max over robots. ``band="robots"`` draws every run
on its own; ``band="seeds"`` draws every group with a band over seeds (none for a single run).

Centralized runs use the same format with one robot and ``bytes`` 0 throughout; on bandwidth plots they are
drawn as a dashed reference line at their final mean.

    from cocol_dist.report import report
    report(["runs/cocol", "runs/dsgd", "runs/central"], "out/")

or ``cocol-dist report runs/cocol runs/dsgd runs/central --out out/``.

Plots need matplotlib (drawn on the Agg canvas, so no display and no global backend change).
"""
from __future__ import annotations

import json
import math
import os
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Union

import numpy as np

__all__ = ["Run", "ReportError", "ReportWarning", "load_run", "plot_metric", "threshold_table", "markdown_table",
           "default_thresholds", "default_higher_is_better", "metrics_of", "report", "group_runs", "group_series",
           "BANDS"]

CONFIG = "config.json"
LOG = "log.jsonl"
X_AXES = {
    "round": "round",
    "bytes": "cumulative bandwidth, all robots (MB)",
    "gradient_evaluations": "gradient evaluations (per robot)",
    "steps": "local steps (per robot)",
    "env_steps": "environment steps",
}
BANDS = ("auto", "seeds", "robots")
# Config keys that do not make two runs different experiments: the seed itself, bookkeeping flags (those a run
# may change on resume), and descriptions that follow from the seed (random graph, data shards) or the machine.
SEED_KEY = "seed"
CENTRALIZED = "centralized"  # config["algorithm"] of a centralized run (cocol_dist.runner.CENTRALIZED)
_NOT_DISTINGUISHING = frozenset({SEED_KEY, "label", "out", "resume", "no_progress", "eval_every", "stop_at",
                                 "checkpoint_every", "timeout", "data_dir", "download", "no_download", "graph",
                                 "data", "versions"})
ACCURACY_THRESHOLDS = (0.90, 0.93, 0.95)
QUARTILES = (0.25, 0.5, 0.75, 1.0)

PathLike = Union[str, "os.PathLike[str]"]


class ReportError(ValueError):
    """A run directory or log that cannot be read, or a metric that no run has. The message is one line."""


class ReportWarning(UserWarning):
    """Something skipped while reading or plotting runs (a truncated last log line, a run without the metric)."""


@dataclass
class Run:
    path: Path
    label: str
    config: dict
    rows: List[dict] = field(default_factory=list)

    def series(self, metric: str, x: str = "round"):
        """(x, mean, min, max) arrays over the rows that have both x and ``metric``_mean."""
        xs, means, los, his = [], [], [], []
        for row in self.rows:
            if x not in row or f"{metric}_mean" not in row:
                continue
            xv, mean = _num(row[x]), _num(row[f"{metric}_mean"])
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
    def centralized(self) -> bool:
        """One model trained on the pooled data: the run's config.json records ``algorithm`` "centralized".
        (A decentralized run that logged no bytes, e.g. one robot alone or no rows yet, is not one.)"""
        return self.config.get("algorithm") == CENTRALIZED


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


def _check_x(x: str):
    if x not in X_AXES:
        raise ReportError(f"x must be one of {', '.join(X_AXES)}, not {x!r}")


def _check_band(band: str):
    if band not in BANDS:
        raise ReportError(f"band must be one of {', '.join(BANDS)}, not {band!r}")


def _seed_stats(values: np.ndarray):
    """Mean, min, max over axis 0 (seeds), ignoring NaN; NaN where no seed has a value."""
    valid = ~np.isnan(values)
    count = valid.sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = np.where(valid, values, 0.0).sum(axis=0) / count
    lo = np.where(valid, values, np.inf).min(axis=0)
    hi = np.where(valid, values, -np.inf).max(axis=0)
    none = count == 0
    return (np.where(none, np.nan, mean), np.where(none, np.nan, lo), np.where(none, np.nan, hi))


def _group_series(runs: Sequence[Run], metric: str, x: str, warn: bool = True):
    """group_series plus the number of runs that had rows with ``x`` and the metric."""
    per_run = [r.series(metric, x)[:2] for r in runs]
    used = [(xs, mean) for xs, mean in per_run if mean.size]
    empty = np.zeros(0)
    if not used:
        return empty, empty, empty, empty, 0
    if all(np.array_equal(xs, used[0][0], equal_nan=True) for xs, _ in used):
        # the usual case: same evaluation cadence, so the seeds are compared row by row
        return (used[0][0].copy(), *_seed_stats(np.vstack([mean for _, mean in used])), len(used))
    curves = []
    for xs, mean in used:
        keep = ~(np.isnan(xs) | np.isnan(mean))
        xs, mean = xs[keep], mean[keep]
        order = np.argsort(xs, kind="stable")
        xs, first = np.unique(xs[order], return_index=True)
        curves.append((xs, mean[order][first]))
    if any(not xs.size for xs, _ in curves):
        if warn:
            warnings.warn(f"a seed has no finite {metric}_mean against {x}; seeds not combined", ReportWarning,
                          stacklevel=3)
        return empty, empty, empty, empty, len(used)
    start, stop = max(xs[0] for xs, _ in curves), min(xs[-1] for xs, _ in curves)
    if start > stop:
        if warn:
            warnings.warn(f"seeds of {runs[0].label!r} share no range of {x}; left out", ReportWarning,
                          stacklevel=3)
        return empty, empty, empty, empty, len(used)
    grid = np.unique(np.concatenate([xs for xs, _ in curves]))
    grid = grid[(grid >= start) & (grid <= stop)]
    return (grid, *_seed_stats(np.vstack([np.interp(grid, xs, mean) for xs, mean in curves])), len(used))


def group_series(runs, metric: str, x: str = "round"):
    """The seed-combined curve of a group of runs: (xs, mean, lo, hi) arrays, where mean is the mean over runs
    (seeds) of each run's ``metric``_mean and lo/hi its min/max over runs (not over robots). xs is in the units
    logged (bytes, not MB).

    When every run is logged at the same x values (same evaluation cadence, the usual case vs rounds) the runs
    are combined row by row, NaN values left out. Otherwise (x = bytes or env_steps, runs stopped at different
    rounds, different cadences) each run's curve is put on a common grid by linear interpolation (numpy.interp)
    over the range of x that every run covers: the grid is the union of the runs' x values in that range, so
    points logged by every run keep their exact values; rows with NaN are dropped first. The curve is empty (with
    a ReportWarning) when the runs share no range. Runs without rows holding ``x`` and the metric are left out."""
    _check_x(x)
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    return _group_series(runs, metric, x)[:4]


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


def default_higher_is_better(metric: str) -> bool:
    """True unless the metric name contains loss, mse or error."""
    name = metric.lower()
    return not any(word in name for word in ("loss", "mse", "error"))


# ---------------------------------------------------------------------------------------------------- plots

def _figure():
    try:
        from matplotlib.backends.backend_agg import FigureCanvasAgg
        from matplotlib.figure import Figure
    except ImportError:  # pragma: no cover - depends on the environment
        raise ReportError("plots need matplotlib: pip install matplotlib") from None
    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    return fig


def _lines(runs: List[Run], metric: str, x: str, band: str, warn: bool = True) -> List[dict]:
    """What plot_metric draws: one dict per line, {"label", "runs", "kind" ("robots" or "seeds"), "xs", "mean",
    "lo", "hi"} (xs in logged units), in the order of runs / groups; lines without data are left out."""
    if band == "robots":
        units = [(label, [run]) for run, label in zip(runs, _labels(runs))]
    else:
        units = group_runs(runs)
    lines = []
    for index, (label, members) in enumerate(units):
        seeds = band == "seeds" or len(members) > 1
        if seeds:
            xs, mean, lo, hi, n = _group_series(members, metric, x, warn=warn)
            label = f"{label} ({n} seed{'s' if n != 1 else ''})"
        else:
            xs, mean, lo, hi = members[0].series(metric, x)
        if not mean.size:
            if warn:
                where = members[0].path if len(members) == 1 else f"{label}"
                warnings.warn(f"{where}: no rows with {metric}_mean and {x}; left out of the plot", ReportWarning,
                              stacklevel=3)
            continue
        lines.append({"index": index, "label": label, "runs": members, "kind": "seeds" if seeds else "robots",
                      "xs": xs, "mean": mean, "lo": lo, "hi": hi,
                      "centralized": all(r.centralized for r in members)})
    return lines


def plot_metric(runs, metric: str, x: str = "round", out_png: PathLike = "plot.png", title: Optional[str] = None,
                log_x: Optional[bool] = None, band: str = "auto") -> Path:
    """Plot ``metric`` against ``x``: per run, the mean over robots as a line and min..max over robots as a band;
    per group of runs that differ only by seed (see group_runs), the mean over seeds of the runs' means as one
    line, legend "label (n seeds)", with min..max over seeds as the band (see group_series: where the seeds'
    x values differ they are interpolated onto a common grid over the range all of them cover).

    band: "auto" (default) draws groups of two or more runs over seeds and single runs over robots; "seeds"
    draws every group over seeds (a single run: its line, no band); "robots" draws every run on its own with
    its band over robots, labels made unique by directory name. The title says which band is drawn.

    x is "round", "bytes" (shown in MB = bytes / 1e6, the cumulative traffic of all robots),
    "gradient_evaluations", "steps" or "env_steps". On the bytes plot a centralized run or group (config
    algorithm "centralized", bytes 0 throughout) is a horizontal dashed reference line at its final mean.
    log_x=None: a log x axis for bytes when the positive values span at least two decades, linear otherwise;
    on a log axis rows with x <= 0 are left out. Each line keeps its colour (its position among the runs, or
    among the groups) across plots. Returns the path of the PNG written.
    """
    _check_x(x)
    _check_band(band)
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    scale = 1e-6 if x == "bytes" else 1.0
    lines = _lines(runs, metric, x, band)

    reference = lambda line: x == "bytes" and line["centralized"]  # noqa: E731
    if log_x is None:
        positive = np.concatenate([ln["xs"][ln["xs"] > 0] * scale for ln in lines if not reference(ln)]
                                  or [np.zeros(0)])
        log_x = x == "bytes" and positive.size > 1 and positive.max() / positive.min() >= 100

    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    for line in lines:
        color, label = f"C{line['index'] % 10}", line["label"]
        xs, mean, lo, hi = line["xs"] * scale, line["mean"], line["lo"], line["hi"]
        if reference(line):
            finite = mean[~np.isnan(mean)]
            if finite.size:
                ax.axhline(finite[-1], color=color, linestyle="--", linewidth=1.5,
                           label=f"{label} (final mean, no traffic)")
            continue
        keep = xs > 0 if log_x else np.ones_like(xs, dtype=bool)
        xs, mean, lo, hi = xs[keep], mean[keep], lo[keep], hi[keep]
        ax.plot(xs, mean, color=color, linewidth=1.8, label=label, marker="o" if xs.size <= 1 else None)
        has_band = ~(np.isnan(lo) | np.isnan(hi))
        if has_band.any():
            ax.fill_between(xs, np.where(has_band, lo, np.nan), np.where(has_band, hi, np.nan), color=color,
                            alpha=0.2, linewidth=0)
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(X_AXES[x])
    ax.set_ylabel(metric)
    if title is None:
        tasks = {str(r.config["task"]) for r in runs if r.config.get("task")}
        title = _title(metric, {ln["kind"] for ln in lines}) + (f" ({tasks.pop()})" if len(tasks) == 1 else "")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if lines:
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    return out_png


def _title(metric: str, kinds) -> str:
    if kinds == {"seeds"}:
        return f"{metric}: mean over seeds, band min..max over seeds"
    if kinds == {"seeds", "robots"}:
        return f"{metric}: band min..max over seeds (groups) or robots (single runs)"
    return f"{metric}: mean over robots, band min..max over robots"


# ---------------------------------------------------------------------------------------------------- tables

def default_thresholds(runs, metric: str, higher_is_better: Optional[bool] = None) -> List[float]:
    """0.90, 0.93, 0.95 for "accuracy"; otherwise the quartiles of the way from the first logged mean to the best
    final mean (of the run with the best final mean): first + q * (best - first) for q = 0.25, 0.5, 0.75, 1."""
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    if metric == "accuracy":
        return list(ACCURACY_THRESHOLDS)
    _check_metric(runs, metric)
    hib = default_higher_is_better(metric) if higher_is_better is None else higher_is_better
    best = None
    for run in runs:
        mean = run.series(metric)[1]
        mean = mean[~np.isnan(mean)]
        if mean.size and (best is None or (mean[-1] > best[1] if hib else mean[-1] < best[1])):
            best = (mean[0], mean[-1])
    if best is None:
        raise ReportError(f"metric {metric!r} has no finite values")
    first, final = best
    return [float(first + q * (final - first)) for q in QUARTILES]


def _reached(m: float, t: float, higher_is_better: bool) -> bool:
    return m >= t if higher_is_better else m <= t


def _has_env_steps(runs: Sequence[Run]) -> bool:
    return any("env_steps" in row for r in runs for row in r.rows)


def _int_if_whole(v):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    v = float(v)
    return int(v) if v.is_integer() else v


def _run_row(run: Run, label: str, metric: str, thresholds, higher_is_better: bool) -> dict:
    logged = [row for row in run.rows if f"{metric}_mean" in row]
    means = [_num(row[f"{metric}_mean"]) for row in logged]
    finite = [m for m in means if not math.isnan(m)]
    cells = []
    for t in thresholds:
        hit = next((row for row, m in zip(logged, means) if _reached(m, t, higher_is_better)), None)
        cells.append({"threshold": t,
                      "round": None if hit is None else hit.get("round"),
                      "mb": None if hit is None else _num(hit.get("bytes", 0)) / 1e6,
                      "env_steps": None if hit is None else _int_if_whole(_num(hit.get("env_steps"))),
                      "seeds_reached": int(hit is not None)})
    return {"run": label, "final_mean": finite[-1] if finite else None, "seeds": 1, "thresholds": cells}


def _first_x(curve, t: float, higher_is_better: bool):
    xs, mean = curve[0], curve[1]
    return next((float(xv) for xv, m in zip(xs, mean) if not math.isnan(m) and _reached(m, t, higher_is_better)),
                None)


def _group_row(members: List[Run], label: str, metric: str, thresholds, higher_is_better: bool) -> dict:
    by_round = _group_series(members, metric, "round", warn=False)
    by_bytes = _group_series(members, metric, "bytes", warn=False)
    by_env = _group_series(members, metric, "env_steps", warn=False) if _has_env_steps(members) else None
    centralized = all(r.centralized for r in members)
    singles = [_run_row(r, r.label, metric, thresholds, higher_is_better) for r in members]
    finite = by_round[1][~np.isnan(by_round[1])]
    cells = []
    for k, t in enumerate(thresholds):
        rnd = _first_x(by_round, t, higher_is_better)
        if centralized:
            mb = None if rnd is None else 0.0
        else:
            nbytes = _first_x(by_bytes, t, higher_is_better)
            mb = None if nbytes is None else nbytes / 1e6
        cells.append({"threshold": t, "round": _int_if_whole(rnd), "mb": mb,
                      "env_steps": None if by_env is None else _int_if_whole(_first_x(by_env, t, higher_is_better)),
                      "seeds_reached": sum(s["thresholds"][k]["seeds_reached"] for s in singles)})
    return {"run": label, "final_mean": float(finite[-1]) if finite.size else None, "seeds": len(members),
            "thresholds": cells}


def threshold_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True,
                    band: str = "auto") -> List[dict]:
    """For each run: its final mean and, per threshold, the first logged round at which the mean over robots
    reaches it (>= when higher is better, <= otherwise), the cumulative MB (bytes / 1e6) and, where logged,
    the environment steps at that row.

    For a group of runs that differ only by seed (see group_runs; with band "auto" or "seeds", not "robots"),
    one row instead: the final value and, separately on each axis (round, bytes, env_steps), the first x at which
    the seed-mean curve of group_series reaches the threshold (so rounds and MB may come from different
    evaluations when seeds are interpolated), and how many of the seeds reached it on their own.

    Returns one dict per run or group: {"run": label, "final_mean": float or None, "seeds": n (1 for a run),
    "thresholds": [{"threshold": t, "round": int or None, "mb": float or None, "env_steps": int or None,
    "seeds_reached": k}, ...]} (None: never reached, or for env_steps not logged; for a group also when the
    seed-mean curve against that axis does not reach it within the range all seeds cover, e.g. MB when the
    seeds' traffic differs)."""
    _check_band(band)
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    thresholds = [float(t) for t in thresholds]
    if band == "robots":
        return [_run_row(run, label, metric, thresholds, higher_is_better) for run, label in zip(runs, _labels(runs))]
    return [_run_row(members[0], label, metric, thresholds, higher_is_better) if len(members) == 1 else
            _group_row(members, label, metric, thresholds, higher_is_better) for label, members in group_runs(runs)]


def _fmt(v, digits=4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}g}"


def _fmt_mb(mb) -> str:
    if mb is None or math.isnan(mb):
        return "n/a"
    if mb == 0:
        return "0"
    return f"{mb:.1f}" if abs(mb) >= 100 else f"{mb:.3g}"


def _md_cell(s: object) -> str:
    return str(s).replace("|", "\\|")


def _fmt_steps(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return str(v) if isinstance(v, int) else f"{v:.6g}"


def markdown_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True,
                   band: str = "auto") -> str:
    """threshold_table as a Markdown table: run | final mean | rounds, MB for each threshold ("never": not reached),
    plus "env steps to" columns when any run logs env_steps and "seeds ≥t" columns ("k/n": k of the n seeds
    reached it) when any row is a group of several seeds."""
    runs = _as_runs(runs)
    rows = threshold_table(runs, metric, thresholds, higher_is_better, band)
    env = _has_env_steps(runs)
    seeds = any(row["seeds"] > 1 for row in rows)
    op = "≥" if higher_is_better else "≤"
    header = ["run", f"final mean {_metric_name(metric)}"]
    for threshold in thresholds:
        t = f"{op}{_fmt(float(threshold))}"
        header += [f"rounds to {t}", f"MB to {t}"] + ([f"env steps to {t}"] if env else []) + \
                  ([f"seeds {t}"] if seeds else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for row in rows:
        cells = [_md_cell(row["run"]), _fmt(row["final_mean"])]
        for c in row["thresholds"]:
            cells += ["never", "–"] if c["round"] is None else [str(c["round"]), _fmt_mb(c["mb"])]
            if env:
                cells.append("–" if c["round"] is None and c["env_steps"] is None else _fmt_steps(c["env_steps"]))
            if seeds:
                cells.append(f"{c['seeds_reached']}/{row['seeds']}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------- report

def report(run_dirs, out_dir: PathLike, metrics: Optional[Sequence[str]] = None,
           thresholds: Optional[Sequence[float]] = None, higher_is_better: Optional[bool] = None,
           band: str = "auto") -> Dict[str, Path]:
    """Write plots and tables for the runs into out_dir and return {name: path} of what was written.

    For each metric (default: every metric logged by the first run): ``<metric>_vs_rounds.png``,
    ``<metric>_vs_bytes.png`` and, when the runs log ``env_steps``, ``<metric>_vs_env_steps.png``. For the
    primary metric (the first one): ``thresholds.md`` with rounds and MB (and env steps) to reach each threshold
    (default: see default_thresholds; higher_is_better default: see default_higher_is_better). ``summary.md``
    links it all together (relative links, renders as a report). band ("auto", "seeds" or "robots") is passed
    to plot_metric and threshold_table: by default runs that differ only by seed are combined.
    """
    _check_band(band)
    runs = _as_runs(run_dirs)
    metrics = [_metric_name(m) for m in metrics] if metrics else metrics_of(runs[0])
    if not metrics:
        raise ReportError(f"{runs[0].path / LOG} logs no metrics (no keys ending in _mean)")
    for m in metrics:
        _check_metric(runs, m)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    axes = [("round", "rounds", "rounds"), ("bytes", "bytes", "bandwidth")]
    if _has_env_steps(runs):
        axes.append(("env_steps", "env_steps", "environment steps"))
    written: Dict[str, Path] = {}
    for m in metrics:
        for x, suffix, _ in axes:
            written[f"{m}_vs_{suffix}"] = plot_metric(runs, m, x, out_dir / f"{m}_vs_{suffix}.png", band=band)

    primary = metrics[0]
    hib = default_higher_is_better(primary) if higher_is_better is None else bool(higher_is_better)
    if thresholds:
        chosen = [float(t) for t in thresholds]
        how = "given"
    else:
        chosen = default_thresholds(runs, primary, hib)
        how = ("default for accuracy" if primary == "accuracy" else
               "default: quartiles of the way from the first logged mean to the best final mean")
    table = markdown_table(runs, primary, chosen, hib, band=band)
    direction = "at least" if hib else "at most"
    explanation = (f"First logged round at which the mean {primary} over robots is {direction} each threshold "
                   f"({'higher' if hib else 'lower'} is better; thresholds {how}), and the cumulative bandwidth of "
                   f"all robots at that evaluation in MB (10^6 bytes)"
                   + (" and the environment steps" if _has_env_steps(runs) else "")
                   + ". \"never\": not reached in the logged rounds.")
    if band != "robots" and any(len(members) > 1 for _, members in group_runs(runs)):
        explanation += (" For runs that differ only by seed (n seeds): the first value, on each axis separately, "
                        "at which the mean over seeds reaches the threshold (seeds interpolated onto a common grid "
                        "where their x values differ; \"n/a\": not reached within the range all seeds "
                        "cover), and \"k/n\": how many seeds reached it on their own.")
    thresholds_md = out_dir / "thresholds.md"
    thresholds_md.write_text(f"# Rounds and bandwidth to reach {primary} thresholds\n\n{explanation}\n\n{table}",
                             encoding="utf-8")
    written["thresholds"] = thresholds_md

    lines = ["# Training report", "", "## Runs", "", "| run | algorithm | task | robots | seed | evaluations "
             "| last round | total MB | directory |", "|---|---|---|---:|---:|---:|---:|---:|---|"]
    for run, label in zip(runs, _labels(runs)):
        c, last = run.config, run.rows[-1]
        lines.append("| " + " | ".join(_md_cell(v) for v in (
            label, c.get("algorithm", "-"), c.get("task", "-"), c.get("robots", "-"), c.get(SEED_KEY, "-"),
            len(run.rows), last.get("round", "-"), _fmt_mb(_num(last.get("bytes", 0)) / 1e6),
            _shown_path(run.path))) + " |")
    lines += ["", f"## Rounds and bandwidth to reach {primary} thresholds", "", explanation, "", table.rstrip(), ""]
    for m in metrics:
        lines += [f"## {m}", ""]
        for _, suffix, name in axes:
            lines += [f"![{m} vs {name}]({written[f'{m}_vs_{suffix}'].name})", ""]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines), encoding="utf-8")
    written["summary"] = summary
    return written


def _shown_path(path) -> str:
    """A run's path as a reader can use it: relative to the working directory when it lies below it."""
    rel = os.path.relpath(str(path))
    return str(path) if rel.startswith("..") else rel
