"""The x axes a metric is drawn and tabulated against: the log keys and their labels."""
from __future__ import annotations

from .errors import ReportError

X_AXES = {
    "round": "round",
    "bytes": "cumulative bandwidth, all robots (MB)",
    "gradient_evaluations": "gradient evaluations (per robot)",
    "steps": "local steps (per robot)",
    "env_steps": "environment steps",
}


def _check_x(x: str) -> None:
    if x not in X_AXES:
        raise ReportError(f"x must be one of {', '.join(X_AXES)}, not {x!r}")
