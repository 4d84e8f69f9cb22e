"""Run-once jobs for the benchmarks: each run writes `done` (wall seconds and the settings it ran with)
when it finishes, so a re-run skips finished runs and redoes runs made with other settings."""
from __future__ import annotations

import json
import os
import re
import shlex
import subprocess
import tempfile
import time


def read_done(path: str) -> dict | None:
    """The `done` record of the run in `path` ({"seconds", "settings", ...}), or None if it has none. An early
    format (benchmarks/scaling.py's first runs) held the wall seconds alone: it reads as settings None."""
    done = os.path.join(path, "done")
    if not os.path.exists(done):
        return None
    record = json.load(open(done))
    return record if isinstance(record, dict) else {"seconds": float(record), "settings": None}


def finished(path: str, settings: dict, unrecorded: bool = False) -> bool:
    """Whether the run in `path` finished with `settings`; with `unrecorded`, a run whose `done` recorded no
    settings (the early format) counts as finished too."""
    record = read_done(path)
    return record is not None and (record["settings"] == settings or (unrecorded and record["settings"] is None))


def wall_seconds(path: str) -> float:
    return read_done(path)["seconds"]


def cpu_seconds(path: str) -> float:
    """The run's CPU seconds where its `done` records them (`mark_done(..., cpu_seconds=...)`), else nan."""
    return read_done(path).get("cpu_seconds", float("nan"))


def run_job(cmd, out: str, settings: dict, cwd: str, env: dict, log: bool = True) -> None:
    """Run `cmd` (which writes run directory `out`) unless it already finished with `settings`; its
    output goes to `out`.txt (with `log` False: to this process's own stdout and stderr)."""
    if finished(out, settings):
        return
    subprocess.run(["rm", "-rf", out], check=True)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    print(f"== {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    if log:
        with open(out + ".txt", "w") as f:
            subprocess.run(cmd, cwd=cwd, env=env, check=True, stdout=f, stderr=subprocess.STDOUT)
    else:
        subprocess.run(cmd, cwd=cwd, env=env, check=True)
    mark_done(out, settings, time.perf_counter() - t0)


def mark_done(path: str, settings: dict, seconds: float, **extra) -> None:
    """Record that the run in `path` finished with `settings` (for runs not started by `run_job`); `extra`
    fields (e.g. cpu_seconds) are stored beside the wall seconds."""
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "done"), "w") as f:
        json.dump({"seconds": seconds, **extra, "settings": settings}, f)


_ABSOLUTE_PATH = re.compile(r"(?<![\w.~])/(?:[\w.+-]+/)*[\w.+-]+")


def portable(text: str, root: str) -> str:
    """`text` with this machine's paths written so that a reader of the checkout `root` can use them:
    temporary run directories as OUT/<name>, the home directory as ~, and paths in or beside the
    checkout relative to it (../shared/data/...). Other absolute paths (/usr/...) stay as they are."""
    tmp, home, near = tempfile.gettempdir(), os.path.expanduser("~"), os.path.dirname(os.path.abspath(root))

    def shown(match: "re.Match[str]") -> str:
        path = os.path.normpath(match.group(0))
        if path.startswith(tmp + os.sep):
            return "OUT/" + os.path.basename(path)
        if path.startswith(near + os.sep) or path == near:
            return os.path.relpath(path, root)
        if path.startswith(home + os.sep):
            return "~" + path[len(home):]
        return match.group(0)

    return _ABSOLUTE_PATH.sub(shown, text)
