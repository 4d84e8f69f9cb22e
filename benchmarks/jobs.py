"""Run-once jobs for the benchmarks: each run writes `done` (wall seconds and the settings it ran with)
when it finishes, so a re-run skips finished runs and redoes runs made with other settings."""
from __future__ import annotations

import json
import os
import shlex
import subprocess
import time


def finished(path: str, settings: dict) -> bool:
    done = os.path.join(path, "done")
    return os.path.exists(done) and json.load(open(done))["settings"] == settings


def wall_seconds(path: str) -> float:
    return json.load(open(os.path.join(path, "done")))["seconds"]


def run_job(cmd, out: str, settings: dict, cwd: str, env: dict) -> None:
    """Run `cmd` (which writes run directory `out`) unless it already finished with `settings`; its
    output goes to `out`.txt."""
    if finished(out, settings):
        return
    subprocess.run(["rm", "-rf", out], check=True)
    os.makedirs(os.path.dirname(out), exist_ok=True)
    print(f"== {shlex.join(cmd)}", flush=True)
    t0 = time.perf_counter()
    with open(out + ".txt", "w") as log:
        subprocess.run(cmd, cwd=cwd, env=env, check=True, stdout=log, stderr=subprocess.STDOUT)
    with open(os.path.join(out, "done"), "w") as f:
        json.dump({"seconds": time.perf_counter() - t0, "settings": settings}, f)


def mark_done(path: str, settings: dict, seconds: float) -> None:
    """Record that the run in `path` finished with `settings` (for runs not started by `run_job`)."""
    os.makedirs(path, exist_ok=True)
    with open(os.path.join(path, "done"), "w") as f:
        json.dump({"seconds": seconds, "settings": settings}, f)
