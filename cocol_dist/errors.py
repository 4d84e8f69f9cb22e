"""The library's exception for bad input.

Library code raises `UsageError` for a flag, a data file, a checkpoint or a run directory it refuses; only
entry points (`cocol_dist.runner.main`, the example scripts, the `cocol-dist` CLI) turn it into a one-line
message and an exit code.
"""
from __future__ import annotations


class UsageError(ValueError):
    """Bad input the user can fix (flags, data, a run directory or checkpoint of another run). The message
    is one line without the "error: " prefix the entry points add."""
