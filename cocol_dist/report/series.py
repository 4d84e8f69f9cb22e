"""Curves to draw: a group's seed-combined curve (mean over seeds, min..max over seeds, interpolated onto a common
grid where the seeds' x values differ) and the lines plot_metric draws for a list of runs."""
from __future__ import annotations

import warnings
from typing import List, Sequence

import numpy as np

from .axes import _check_x
from .errors import ReportError, ReportWarning
from .runs import Run, _as_runs, _check_metric, _check_x_logged, _labels, _metric_name, group_runs

BANDS = ("auto", "seeds", "robots")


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
    a ReportWarning) when the runs share no range. Runs without rows holding ``x`` and the metric are left out.
    x="time" reads each run's Run.time_axis (simulated_time, else training_time, else wall_time)."""
    _check_x(x)
    runs = _as_runs(runs)
    metric = _metric_name(metric)
    _check_metric(runs, metric)
    _check_x_logged(runs, x)
    return _group_series(runs, metric, x)[:4]


def _lines(runs: List[Run], metric: str, x: str, band: str, warn: bool = True) -> List[dict]:
    """What plot_metric draws: one dict per line, {"label", "runs", "kind" ("robots" or "seeds"), "xs", "mean",
    "lo", "hi", "centralized", "x_keys"} (xs in logged units; x_keys: the log keys x read in the line's runs,
    which differ from x only for "time"), in the order of runs / groups; lines without data are left out."""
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
                      "centralized": all(r.centralized for r in members),
                      "x_keys": {r.x_key(x) for r in members if r.logs(x)}})
    return lines
