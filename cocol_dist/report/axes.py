"""The x axes a metric is drawn and tabulated against: the log keys, their labels, and "time", which every run
resolves to the best clock it logged."""
from __future__ import annotations

import math
from typing import Iterable, Optional

from .errors import ReportError

TIME = "time"
# What "time" resolves to, in order of preference: the time a real team on the modelled link would have needed
# (simulated-backend runs with a link model), the run's own time less the evaluations we inserted, and the bare
# clock (the only one older logs have).
TIME_AXES = ("simulated_time", "training_time", "wall_time")
TIME_KINDS = {"simulated_time": "simulated", "training_time": "training (measured)",
              "wall_time": "wall clock (measured)"}
X_AXES = {
    "round": "round",
    "bytes": "cumulative bandwidth, all robots (MB)",
    "gradient_evaluations": "gradient evaluations (per robot)",
    "steps": "local steps (per robot)",
    "env_steps": "environment steps",
    TIME: "time (s)",
    "simulated_time": "simulated time on the modelled link (s)",
    "training_time": "training time, evaluations left out (s)",
    "wall_time": "wall-clock time (s)",
}


def _check_x(x: str) -> None:
    if x not in X_AXES:
        raise ReportError(f"x must be one of {', '.join(X_AXES)}, not {x!r}")


def time_axis(rows: Iterable[dict]) -> Optional[str]:
    """The key that x="time" means for a run with these log rows: the first of TIME_AXES that some row holds a
    number for, None when no row has one."""
    rows = list(rows)
    return next((key for key in TIME_AXES if any(_is_number(row.get(key)) for row in rows)), None)


def _is_number(value) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def axis_label(x: str, keys: Iterable[str]) -> str:
    """The x-axis label; for x="time" it names the clock (keys: what the drawn runs resolved "time" to) and, when
    the runs resolved it differently, every clock in the plot."""
    if x != TIME:
        return X_AXES[x]
    keys = set(keys)
    used = [key for key in TIME_AXES if key in keys]
    if not used:
        return X_AXES[TIME]
    if len(used) == 1:
        return X_AXES[used[0]]
    return "time (s): " + " / ".join(TIME_KINDS[key] for key in used)
