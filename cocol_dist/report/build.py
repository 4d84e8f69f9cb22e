"""report(): every plot and table for a list of runs written into one directory, with summary.md linking them."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Dict, Optional, Sequence

from .errors import ReportError
from .plots import plot_metric
from .runs import LOG, SEED_KEY, PathLike, _as_runs, _check_metric, _labels, _metric_name, _num, \
    default_higher_is_better, group_runs, metrics_of
from .series import _check_band
from .tables import _fmt_mb, _has_env_steps, _has_time, _md_cell, default_thresholds, markdown_table

# How the threshold explanation names each clock that x="time" can resolve to (axes.TIME_AXES).
CLOCKS = {"simulated_time": "simulated_time, the time a real team on the run's modelled link would have needed",
          "training_time": "training_time, the run's wall-clock time less the time spent evaluating",
          "wall_time": "wall_time, the run's wall-clock time, evaluations included"}


def report(run_dirs, out_dir: PathLike, metrics: Optional[Sequence[str]] = None,
           thresholds: Optional[Sequence[float]] = None, higher_is_better: Optional[bool] = None,
           band: str = "auto") -> Dict[str, Path]:
    """Write plots and tables for the runs into out_dir and return {name: path} of what was written.

    For each metric (default: every metric logged by the first run): ``<metric>_vs_rounds.png``,
    ``<metric>_vs_bytes.png``, when the runs log ``env_steps`` ``<metric>_vs_env_steps.png``, and when they log
    a clock ``<metric>_vs_time.png`` (x="time": simulated_time, else training_time, else wall_time, per run).
    For the primary metric (the first one): ``thresholds.md`` with rounds and MB (and env steps and seconds) to
    reach each threshold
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
    if _has_time(runs):
        axes.append(("time", "time", "time"))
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
                   + (f", and the seconds since the start at that evaluation ({_clocks(runs)})" if _has_time(runs)
                      else "")
                   + ". \"never\": not reached in the logged rounds.")
    if band != "robots" and any(len(members) > 1 for _, members in group_runs(runs)):
        explanation += (" For runs that differ only by seed (n seeds): the first value, on each axis separately, "
                        "at which the mean over seeds reaches the threshold (seeds interpolated onto a common grid "
                        "where their x values differ; \"n/a\": not reached within the range all seeds "
                        "cover), and \"k/n\": how many seeds reached it on their own."
                        + (" Seconds of a group: the mean over the seeds that reached the threshold of each one's "
                           "own seconds, with their min–max in parentheses." if _has_time(runs) else ""))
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


def _clocks(runs) -> str:
    """Which clock the seconds come from, for each clock some run uses."""
    used = {r.time_axis for r in runs}
    return "; ".join(text for key, text in CLOCKS.items() if key in used)


def _shown_path(path) -> str:
    """A run's path as a reader can use it: relative to the working directory when it lies below it."""
    rel = os.path.relpath(str(path))
    return str(path) if rel.startswith("..") else rel
