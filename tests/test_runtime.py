"""cd.init's own checks (each in a fresh interpreter, so no process group leaks into the test session)."""
import os
import subprocess
import sys


INIT = ("import cocol_dist as cd\n"
        "try:\n    cd.init({args})\nexcept Exception as e:\n    print(type(e).__name__, e)\n")


def _run(code, env=None):
    clean = {k: v for k, v in os.environ.items() if k not in ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")}
    return subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60,
                          env={**clean, **(env or {})}).stdout


def test_partial_torchrun_environment_is_named():
    out = _run(INIT.format(args=""), env={"RANK": "0"})
    assert "RuntimeError cd.init(): environment has ['RANK'] but lacks" in out and "torchrun" in out


def test_non_positive_timeout_is_refused():
    out = _run(INIT.format(args="timeout=0"))
    assert "ValueError timeout must be a positive number of seconds, got 0" in out


def test_a_plain_python_run_is_a_team_of_one():
    out = _run("import cocol_dist as cd\ncd.init()\nprint('team', cd.rank(), cd.world_size())\ncd.shutdown()\n")
    assert "team 0 1" in out
