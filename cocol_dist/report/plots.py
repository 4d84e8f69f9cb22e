"""plot_metric: one PNG of a metric against an x axis, a line per run or per seed group, drawn on matplotlib's Agg
canvas (no display, no global backend change)."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

import numpy as np

from .axes import TIME, TIME_AXES, TIME_KINDS, _check_x, axis_label
from .errors import ReportError
from .runs import PathLike, _as_runs, _check_metric, _check_x_logged, _metric_name
from .series import _check_band, _lines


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
                log_x: Optional[bool] = None, band: str = "auto") -> Path:
    """Plot ``metric`` against ``x``: per run, the mean over robots as a line and min..max over robots as a band;
    per group of runs that differ only by seed (see group_runs), the mean over seeds of the runs' means as one
    line, legend "label (n seeds)", with min..max over seeds as the band (see group_series: where the seeds'
    x values differ they are interpolated onto a common grid over the range all of them cover).

    band: "auto" (default) draws groups of two or more runs over seeds and single runs over robots; "seeds"
    draws every group over seeds (a single run: its line, no band); "robots" draws every run on its own with
    its band over robots, labels made unique by directory name. The title says which band is drawn.

    x is "round", "bytes" (shown in MB = bytes / 1e6, the cumulative traffic of all robots),
    "gradient_evaluations", "steps", "env_steps", "simulated_time", "training_time", "wall_time" (seconds), or
    "time": each run's Run.time_axis (simulated_time, else training_time, else wall_time); the axis label names
    the clock, and where the runs' clocks differ it lists them and every legend entry names its own. A ReportError
    when no run logs x. On the bytes plot a centralized run or group (config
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
    _check_x_logged(runs, x)
    scale = 1e-6 if x == "bytes" else 1.0
    lines = _lines(runs, metric, x, band)

    reference = lambda line: x == "bytes" and line["centralized"]  # noqa: E731
    if log_x is None:
        positive = np.concatenate([ln["xs"][ln["xs"] > 0] * scale for ln in lines if not reference(ln)]
                                  or [np.zeros(0)])
        log_x = x == "bytes" and positive.size > 1 and positive.max() / positive.min() >= 100

    fig = _figure()
    ax = fig.add_subplot(1, 1, 1)
    x_label, legends = _x_label_and_legends(lines, x)
    for line, label in zip(lines, legends):
        color = f"C{line['index'] % 10}"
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
    ax.set_xlabel(x_label)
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


def _x_label_and_legends(lines, x: str):
    """The x-axis label and each line's legend entry. With x="time" over runs whose clocks differ (simulated on
    one, measured on another) the label lists the clocks and each entry says which one its line uses."""
    keys = set().union(*(line["x_keys"] for line in lines))
    legends = [line["label"] for line in lines]
    if x == TIME and len(keys) > 1:
        legends = [f"{line['label']} [{', '.join(TIME_KINDS[k] for k in TIME_AXES if k in line['x_keys'])}]"
                   for line in lines]
    return axis_label(x, keys), legends


def _title(metric: str, kinds) -> str:
    if kinds == {"seeds"}:
        return f"{metric}: mean over seeds, band min..max over seeds"
    if kinds == {"seeds", "robots"}:
        return f"{metric}: band min..max over seeds (groups) or robots (single runs)"
    return f"{metric}: mean over robots, band min..max over robots"


