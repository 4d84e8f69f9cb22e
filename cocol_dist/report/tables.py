"""Threshold tables: per run or seed group, the final mean and the rounds, MB (and environment steps) at which a
metric first reaches each threshold, as dicts (threshold_table) or Markdown (markdown_table)."""
from __future__ import annotations

import math
from typing import List, Optional, Sequence

import numpy as np

from .axes import TIME_AXES
from .errors import ReportError
from .runs import Run, _as_runs, _check_metric, _labels, _metric_name, _num, default_higher_is_better, group_runs
from .series import _check_band, _group_series

ACCURACY_THRESHOLDS = (0.90, 0.93, 0.95)
QUARTILES = (0.25, 0.5, 0.75, 1.0)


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


def _has_time(runs: Sequence[Run]) -> bool:
    return any(r.time_axis is not None for r in runs)


def _time_axes(runs: Sequence[Run]) -> Optional[str]:
    """The clock the runs' seconds are read from (Run.time_axis), " / "-joined where they differ; None for none."""
    keys = {r.time_axis for r in runs}
    return " / ".join(key for key in TIME_AXES if key in keys) or None


def _finite(v: float) -> Optional[float]:
    return None if math.isnan(v) else v


def _int_if_whole(v):
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return None
    v = float(v)
    return int(v) if v.is_integer() else v


def _run_row(run: Run, label: str, metric: str, thresholds, higher_is_better: bool) -> dict:
    logged = [row for row in run.rows if f"{metric}_mean" in row]
    means = [_num(row[f"{metric}_mean"]) for row in logged]
    finite = [m for m in means if not math.isnan(m)]
    clock = run.time_axis
    cells = []
    for t in thresholds:
        hit = next((row for row, m in zip(logged, means) if _reached(m, t, higher_is_better)), None)
        seconds = None if hit is None or clock is None else _finite(_num(hit.get(clock)))
        cells.append({"threshold": t,
                      "round": None if hit is None else hit.get("round"),
                      "mb": None if hit is None else _num(hit.get("bytes", 0)) / 1e6,
                      "env_steps": None if hit is None else _int_if_whole(_num(hit.get("env_steps"))),
                      "seconds": seconds, "seconds_min": seconds, "seconds_max": seconds,
                      "seeds_reached": int(hit is not None)})
    return {"run": label, "final_mean": finite[-1] if finite else None, "seeds": 1, "time_axis": clock,
            "thresholds": cells}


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
        # seconds are not read off the seed-mean curve: each seed's own time to the threshold, then its spread
        seconds = [s["thresholds"][k]["seconds"] for s in singles if s["thresholds"][k]["seconds"] is not None]
        cells.append({"threshold": t, "round": _int_if_whole(rnd), "mb": mb,
                      "env_steps": None if by_env is None else _int_if_whole(_first_x(by_env, t, higher_is_better)),
                      "seconds": float(np.mean(seconds)) if seconds else None,
                      "seconds_min": min(seconds) if seconds else None,
                      "seconds_max": max(seconds) if seconds else None,
                      "seeds_reached": sum(s["thresholds"][k]["seeds_reached"] for s in singles)})
    return {"run": label, "final_mean": float(finite[-1]) if finite.size else None, "seeds": len(members),
            "time_axis": _time_axes(members), "thresholds": cells}


def threshold_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True,
                    band: str = "auto") -> List[dict]:
    """For each run: its final mean and, per threshold, the first logged round at which the mean over robots
    reaches it (>= when higher is better, <= otherwise), the cumulative MB (bytes / 1e6) and, where logged,
    the environment steps and the seconds at that row. Seconds are read from the run's Run.time_axis:
    simulated_time where logged, else training_time, else wall_time.

    For a group of runs that differ only by seed (see group_runs; with band "auto" or "seeds", not "robots"),
    one row instead: the final value and, separately on each axis (round, bytes, env_steps), the first x at which
    the seed-mean curve of group_series reaches the threshold (so rounds and MB may come from different
    evaluations when seeds are interpolated), and how many of the seeds reached it on their own. Seconds are the
    exception: the mean, min and max over the seeds that reached the threshold of each one's own seconds.

    Returns one dict per run or group: {"run": label, "final_mean": float or None, "seeds": n (1 for a run),
    "time_axis": the clock of the seconds (" / "-joined where a group's seeds differ; None: no clock logged),
    "thresholds": [{"threshold": t, "round": int or None, "mb": float or None, "env_steps": int or None,
    "seconds", "seconds_min", "seconds_max": float or None (all three equal for a run), "seeds_reached": k},
    ...]} (None: never reached, or for env_steps and seconds not logged; for a group also when the seed-mean
    curve against that axis does not reach it within the range all seeds cover, e.g. MB when the seeds'
    traffic differs)."""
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


def _fmt_seconds(v) -> str:
    if v is None or math.isnan(v):
        return "n/a"
    if abs(v) >= 100:
        return f"{v:.0f}"
    # below a second, hundredths: a run's first evaluation at 5e-06 s reads 0, not in exponent notation
    return f"{v:.3g}" if abs(v) >= 1 else f"{v:.2f}".rstrip("0").rstrip(".")


def _seconds_cell(cell: dict, clock: Optional[str]) -> str:
    """Seconds to a threshold: "mean (min–max)" where seeds differ, and the clock where the table mixes clocks."""
    if cell["round"] is None and cell["seconds"] is None:
        return "–"
    text = _fmt_seconds(cell["seconds"])
    if cell["seconds"] is not None and cell["seconds_min"] != cell["seconds_max"]:
        text += f" ({_fmt_seconds(cell['seconds_min'])}–{_fmt_seconds(cell['seconds_max'])})"
    return text if clock is None or cell["seconds"] is None else f"{text} ({clock})"


def _md_cell(s: object) -> str:
    return str(s).replace("|", "\\|")


def _fmt_steps(v) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "n/a"
    return str(v) if isinstance(v, int) else f"{v:.6g}"


def markdown_table(runs, metric: str, thresholds: Sequence[float], higher_is_better: bool = True,
                   band: str = "auto") -> str:
    """threshold_table as a Markdown table: run | final mean | rounds, MB for each threshold ("never": not reached),
    plus "env steps to" columns when any run logs env_steps, "seconds to" columns when any run logs a clock
    (a group: mean over the seeds that reached it, with their min–max; each cell names its clock where the rows'
    clocks differ) and "seeds ≥t" columns ("k/n": k of the n seeds reached it) when any row is a group of
    several seeds."""
    runs = _as_runs(runs)
    rows = threshold_table(runs, metric, thresholds, higher_is_better, band)
    env, timed = _has_env_steps(runs), _has_time(runs)
    mixed_clocks = len({row["time_axis"] for row in rows if row["time_axis"] is not None}) > 1
    seeds = any(row["seeds"] > 1 for row in rows)
    op = "≥" if higher_is_better else "≤"
    header = ["run", f"final mean {_metric_name(metric)}"]
    for threshold in thresholds:
        t = f"{op}{_fmt(float(threshold))}"
        header += [f"rounds to {t}", f"MB to {t}"] + ([f"env steps to {t}"] if env else []) + \
                  ([f"seconds to {t}"] if timed else []) + ([f"seeds {t}"] if seeds else [])
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(["---"] + ["---:"] * (len(header) - 1)) + "|"]
    for row in rows:
        cells = [_md_cell(row["run"]), _fmt(row["final_mean"])]
        for c in row["thresholds"]:
            cells += ["never", "–"] if c["round"] is None else [str(c["round"]), _fmt_mb(c["mb"])]
            if env:
                cells.append("–" if c["round"] is None and c["env_steps"] is None else _fmt_steps(c["env_steps"]))
            if timed:
                cells.append(_seconds_cell(c, row["time_axis"] if mixed_clocks else None))
            if seeds:
                cells.append(f"{c['seeds_reached']}/{row['seeds']}")
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"

