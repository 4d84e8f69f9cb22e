"""Start a real gloo process group of N robots for a test, with a hard timeout.

`run_group(worker, n, ...)` forks N processes; each calls `cd.init` on a fresh loopback port, runs
`worker(rank, n, *args)` and returns its result to the parent (via torch.save). If any rank is still
running after `timeout` seconds every rank is killed and the test fails, naming the stuck ranks, so a
hang costs seconds, not the CI budget.
"""
from __future__ import annotations

import multiprocessing as mp
import os
import socket
import tempfile
import time
import traceback

import torch

import cocol_dist as cd

# torch.optim imports torch._dynamo lazily on first use (~1 s of CPU per process); do it once here so
# the forked robots inherit it instead of paying for it N times on a 2-core machine.
torch.optim.SGD([torch.zeros(1, requires_grad=True)], lr=0.1)


class RankFailed(AssertionError):
    def __init__(self, errors):
        self.errors = errors  # {rank: (exception type name, message, traceback)}
        lines = [f"rank {r}: {name}: {msg}" for r, (name, msg, _) in sorted(errors.items())]
        first_tb = next(iter(sorted(errors.items())))[1][2]
        super().__init__("\n".join(lines) + "\n--- first traceback ---\n" + first_tb)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _child(worker, rank, n, port, args, out_dir, comm_timeout):
    path = os.path.join(out_dir, f"{rank}.pt")
    try:
        cd.init(init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=n, timeout=comm_timeout)
        result = worker(rank, n, *args)
        torch.save({"ok": True, "result": result}, path)
        cd.shutdown()
        code = 0
    except BaseException as exc:  # report every failure, including our own clear errors
        torch.save({"ok": False, "error": (type(exc).__name__, str(exc), traceback.format_exc())}, path)
        code = 1
    os._exit(code)  # skip atexit handlers inherited from pytest


def run_group(worker, n, *args, timeout: float = 60.0, comm_timeout: float = 20.0, expect_failure=False):
    """Run `worker(rank, n, *args)` on n robots; return the list of results (rank order).

    With expect_failure=True, return {rank: (type name, message)} of the ranks that raised instead."""
    ctx = mp.get_context("fork")  # fast start; children set one torch thread before any parallel work
    port = _free_port()
    with tempfile.TemporaryDirectory() as out_dir:
        procs = [ctx.Process(target=_child, args=(worker, r, n, port, args, out_dir, comm_timeout))
                 for r in range(n)]
        for p in procs:
            p.start()
        deadline = time.monotonic() + timeout
        for p in procs:
            p.join(max(0.0, deadline - time.monotonic()))
        stuck = [r for r, p in enumerate(procs) if p.is_alive()]
        for p in procs:
            if p.is_alive():
                p.kill()
                p.join()
        if stuck:
            raise AssertionError(f"ranks {stuck} of {n} still running after {timeout:g} s (hang)")
        reports = {}
        for r in range(n):
            path = os.path.join(out_dir, f"{r}.pt")
            reports[r] = torch.load(path, weights_only=False) if os.path.exists(path) else {
                "ok": False, "error": ("Crashed", f"exit code {procs[r].exitcode}", "")}
    errors = {r: rep["error"] for r, rep in reports.items() if not rep["ok"]}
    if expect_failure:
        if not errors:
            raise AssertionError("expected a failure, but every rank succeeded")
        return {r: (name, msg) for r, (name, msg, _) in errors.items()}
    if errors:
        raise RankFailed(errors)
    return [reports[r]["result"] for r in range(n)]


def crash_then_resume(task, argv, crash_at: int) -> str:
    """Run `task` in this process until the training round `crash_at`, where it crashes (a stand-in for a
    killed process), then run it again with the same flags (which must include --resume); returns the
    run directory."""
    import pytest

    from cocol_dist import runner

    session = runner.Session(task, runner.build_parser(task).parse_args(argv))
    original = session.train_round

    def failing():
        if session.round == crash_at:
            raise RuntimeError("simulated crash")
        original()
    session.train_round = failing
    with pytest.raises(RuntimeError, match="simulated crash"):
        session.run()
    session.log.close()
    return runner.run(type(task)(), argv)
