"""Plots and tables from training runs: metric vs rounds and vs bandwidth, rounds/MB to reach thresholds.

A run is a directory written by the training runner, holding

* ``config.json``: a JSON object; ``label`` (legend name), ``algorithm``, ``task`` and ``robots`` are used here;
* ``log.jsonl``: one JSON object per evaluation, appended as training goes, e.g.
  ``{"round": 20, "steps": 40, "gradient_evaluations": 40, "bytes": 9123456, "accuracy_mean": 0.5,
  "accuracy_min": 0.1, "accuracy_max": 0.9, "robots": {"accuracy": [...]}, ...}``. ``bytes`` is the
  cumulative algorithm traffic summed over all robots; every metric M has ``M_mean``/``M_min``/``M_max``.
  A run stopped early may end in a partial line: it is ignored with a warning.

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
           "default_thresholds", "default_higher_is_better", "metrics_of", "report"]

CONFIG = "config.json"
LOG = "log.jsonl"
X_AXES = {
    "round": "round",
    "bytes": "cumulative bandwidth, all robots (MB)",
    "gradient_evaluations": "gradient evaluations (per robot)",
    "steps": "local steps (per robot)",
}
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
        """No algorithm traffic logged at all (bytes 0, or absent, in every row)."""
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


def plot_metric(runs, metric: str, x: str = "round", out_png: PathLike = "plot.png", title: Optional[str] = None,
                log_x: Optional[bool] = None) -> Path:
    """Plot ``metric`` against ``x`` for each run: the mean over robots as a line, min..max over robots as a band.

    x is "round", "bytes" (shown in MB = bytes / 1e6, the cumulative traffic of all robots),
    "gradient_evaluations" or "steps". On the bytes plot a centralized run (bytes 0 throughout) is a
    horizontal dashed reference line at its final mean. log_x=None: a log x axis for bytes when the positive
    values span at least two decades, linear otherwise; on a log axis rows with x <= 0 are left out.
    Each run keeps its colour (its position in ``runs``) across plots. Returns the path of the PNG written.
    """
    if x not in X_AXES:
        raise ReportError(f"x must be one of {', '.join(X_AXES)}, not {x!r}")
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    scale = 1e-6 if x == "bytes" else 1.0

    series = []
    for i, (run, label) in enumerate(zip(runs, _labels(runs))):
        xs, mean, lo, hi = run.series(metric, x)
        if not mean.size:
            warnings.warn(f"{run.path}: no rows with {metric}_mean and {x}; left out of the plot", ReportWarning,
                          stacklevel=2)
            continue
        series.append((f"C{i % 10}", label, run, xs * scale, mean, lo, hi))

    reference = lambda run: x == "bytes" and run.centralized  # noqa: E731
    if log_x is None:
        positive = np.concatenate([s[3][s[3] > 0] for s in series if not reference(s[2])] or [np.zeros(0)])
        log_x = x == "bytes" and positive.size > 1 and positive.max() / positive.min() >= 100

    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    for color, label, run, xs, mean, lo, hi in series:
        if reference(run):
            finite = mean[~np.isnan(mean)]
            if finite.size:
                ax.axhline(finite[-1], color=color, linestyle="--", linewidth=1.5,
                           label=f"{label} (final mean, no traffic)")
            continue
        keep = xs > 0 if log_x else np.ones_like(xs, dtype=bool)
        xs, mean, lo, hi = xs[keep], mean[keep], lo[keep], hi[keep]
        ax.plot(xs, mean, color=color, linewidth=1.8, label=label, marker="o" if xs.size <= 1 else None)
        band = ~(np.isnan(lo) | np.isnan(hi))
        if band.any():
            ax.fill_between(xs, np.where(band, lo, np.nan), np.where(band, hi, np.nan), color=color, alpha=0.2,
                            linewidth=0)
    if log_x:
        ax.set_xscale("log")
    ax.set_xlabel(X_AXES[x])
    ax.set_ylabel(metric)
    if title is None:
        tasks = {str(r.config["task"]) for r in runs if r.config.get("task")}
        title = f"{metric}: mean over robots, band min..max" + (f" ({tasks.pop()})" if len(tasks) == 1 else "")
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if series:
        ax.legend(loc="best", fontsize="small")
    fig.tight_layout()
    out_png = Path(out_png)
    out_png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out_png, dpi=120)
    return out_png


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


def threshold_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True) -> List[dict]:
    """For each run: its final mean and, per threshold, the first logged round at which the mean over robots
    reaches it (>= when higher is better, <= otherwise) and the cumulative MB (bytes / 1e6) at that row.

    Returns one dict per run: {"run": label, "final_mean": float or None,
    "thresholds": [{"threshold": t, "round": int or None, "mb": float or None}, ...]} (None: never reached)."""
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    out = []
    for run, label in zip(runs, _labels(runs)):
        logged = [row for row in run.rows if f"{metric}_mean" in row]
        means = [_num(row[f"{metric}_mean"]) for row in logged]
        finite = [m for m in means if not math.isnan(m)]
        cells = []
        for t in thresholds:
            t = float(t)
            hit = next((row for row, m in zip(logged, means) if (m >= t if higher_is_better else m <= t)), None)
            cells.append({"threshold": t,
                          "round": None if hit is None else hit.get("round"),
                          "mb": None if hit is None else _num(hit.get("bytes", 0)) / 1e6})
        out.append({"run": label, "final_mean": finite[-1] if finite else None, "thresholds": cells})
    return out


def _fmt(v, digits=4) -> str:
    return "n/a" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{digits}g}"


def _fmt_mb(mb) -> str:
    if mb is None or math.isnan(mb):
        return "n/a"
    if mb == 0:
        return "0"
    return f"{mb:.1f}" if abs(mb) >= 100 else f"{mb:.3g}"


def _md_cell(s: str) -> str:
    return str(s).replace("|", "\\|")


def markdown_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True) -> str:
    """threshold_table as a Markdown table: run | final mean | rounds, MB for each threshold ("never": not reached)."""
    rows = threshold_table(runs, metric, thresholds, higher_is_better)
    op = "≥" if higher_is_better else "≤"
    header = ["run", f"final mean {_metric_name(metric)}"]
    for t in thresholds:
        header += [f"rounds to {op}{_fmt(float(t))}", f"MB to {op}{_fmt(float(t))}"]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for row in rows:
        cells = [_md_cell(row["run"]), _fmt(row["final_mean"])]
        for c in row["thresholds"]:
            cells += ["never", "–"] if c["round"] is None else [str(c["round"]), _fmt_mb(c["mb"])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------------------------- report

def report(run_dirs, out_dir: PathLike, metrics: Optional[Sequence[str]] = None,
           thresholds: Optional[Sequence[float]] = None, higher_is_better: Optional[bool] = None) -> Dict[str, Path]:
    """Write plots and tables for the runs into out_dir and return {name: path} of what was written.

    For each metric (default: every metric logged by the first run): ``<metric>_vs_rounds.png`` and
    ``<metric>_vs_bytes.png``. For the primary metric (the first one): ``thresholds.md`` with rounds and MB to
    reach each threshold (default: see default_thresholds; higher_is_better default: see
    default_higher_is_better). ``summary.md`` links it all together (relative links, renders as a report).
    """
    runs = _as_runs(run_dirs)
    metrics = [_metric_name(m) for m in metrics] if metrics else metrics_of(runs[0])
    if not metrics:
        raise ReportError(f"{runs[0].path / LOG} logs no metrics (no keys ending in _mean)")
    for m in metrics:
        _check_metric(runs, m)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)

    written: Dict[str, Path] = {}
    for m in metrics:
        for x, suffix in (("round", "rounds"), ("bytes", "bytes")):
            written[f"{m}_vs_{suffix}"] = plot_metric(runs, m, x, out_dir / f"{m}_vs_{suffix}.png")

    primary = metrics[0]
    hib = default_higher_is_better(primary) if higher_is_better is None else bool(higher_is_better)
    if thresholds:
        chosen = [float(t) for t in thresholds]
        how = "given"
    else:
        chosen = default_thresholds(runs, primary, hib)
        how = ("default for accuracy" if primary == "accuracy" else
               "default: quartiles of the way from the first logged mean to the best final mean")
    table = markdown_table(runs, primary, chosen, hib)
    direction = "at least" if hib else "at most"
    explanation = (f"First logged round at which the mean {primary} over robots is {direction} each threshold "
                   f"({'higher' if hib else 'lower'} is better; thresholds {how}), and the cumulative bandwidth of "
                   f"all robots at that evaluation in MB (10^6 bytes). \"never\": not reached in the logged rounds.")
    thresholds_md = out_dir / "thresholds.md"
    thresholds_md.write_text(f"# Rounds and bandwidth to reach {primary} thresholds\n\n{explanation}\n\n{table}",
                             encoding="utf-8")
    written["thresholds"] = thresholds_md

    lines = ["# Training report", "", "## Runs", "", "| run | algorithm | task | robots | evaluations | last round "
             "| total MB | directory |", "|---|---|---|---:|---:|---:|---:|---|"]
    for run, label in zip(runs, _labels(runs)):
        c, last = run.config, run.rows[-1]
        lines.append("| " + " | ".join(_md_cell(v) for v in (
            label, c.get("algorithm", "-"), c.get("task", "-"), c.get("robots", "-"), len(run.rows),
            last.get("round", "-"), _fmt_mb(_num(last.get("bytes", 0)) / 1e6), run.path)) + " |")
    lines += ["", f"## Rounds and bandwidth to reach {primary} thresholds", "", explanation, "", table.rstrip(), ""]
    for m in metrics:
        lines += [f"## {m}", "", f"![{m} vs rounds]({written[f'{m}_vs_rounds'].name})", "",
                  f"![{m} vs bandwidth]({written[f'{m}_vs_bytes'].name})", ""]
    summary = out_dir / "summary.md"
    summary.write_text("\n".join(lines), encoding="utf-8")
    written["summary"] = summary
    return written
