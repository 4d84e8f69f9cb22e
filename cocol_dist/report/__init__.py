"""Plots and tables from training runs: metric vs rounds, bandwidth, environment steps and time, rounds/MB/seconds
to reach thresholds, with runs that differ only by seed drawn as one line (mean over seeds, band min..max over seeds).

A run is a directory written by the training runner, holding

* ``config.json``: a JSON object; ``label`` (legend name), ``algorithm``, ``task`` and ``robots`` are used here;
* ``log.jsonl``: one JSON object per evaluation, appended as training goes, e.g.
  ``{"round": 20, "steps": 40, "gradient_evaluations": 40, "bytes": 9123456, "accuracy_mean": 0.5,
  "accuracy_min": 0.1, "accuracy_max": 0.9, "robots": {"accuracy": [...]}, ...}``. ``bytes`` is the
  cumulative algorithm traffic summed over all robots; every metric M has ``M_mean``/``M_min``/``M_max``.
  A run stopped early may end in a partial line: it is ignored with a warning.

Reinforcement-learning runs also log ``env_steps`` (cumulative environment steps) in each row; report() then
adds a plot against it and an env-steps column to the threshold table.

Time: rows log ``wall_time`` (seconds since the start), and newer runs also ``evaluation_seconds``,
``compute_seconds``, ``communication_seconds`` (cumulative), ``training_time`` (wall_time less
evaluation_seconds) and, on the simulated network with a link model, ``simulated_time`` (what a real team on that
link would have needed). ``x="time"`` reads, per run, simulated_time where it has it, else training_time, else
wall_time (Run.time_axis); the clocks can also be named. report() adds a plot against time and a
seconds-to-threshold column when the runs log a clock.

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

from .axes import TIME_AXES, X_AXES
from .build import report
from .errors import ReportError, ReportWarning
from .plots import plot_metric
from .runs import CONFIG, LOG, Run, default_higher_is_better, group_runs, load_run, metrics_of
from .series import BANDS, group_series
from .tables import default_thresholds, markdown_table, threshold_table

__all__ = ["Run", "ReportError", "ReportWarning", "load_run", "plot_metric", "threshold_table", "markdown_table",
           "default_thresholds", "default_higher_is_better", "metrics_of", "report", "group_runs", "group_series",
           "BANDS", "X_AXES", "TIME_AXES", "CONFIG", "LOG"]
