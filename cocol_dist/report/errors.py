"""The errors and warnings of cocol_dist.report."""


class ReportError(ValueError):
    """A run directory or log that cannot be read, or a metric or x axis that no run has. The message is one line."""


class ReportWarning(UserWarning):
    """Something skipped while reading or plotting runs (a truncated last log line, a run without the metric)."""
