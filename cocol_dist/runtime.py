"""Process-group lifecycle: one robot = one OS process in a torch.distributed group.

`init()` reads torchrun's environment (RANK, WORLD_SIZE, MASTER_ADDR, MASTER_PORT). Run outside torchrun,
it starts a world of one robot on loopback, so a script also works as plain `python script.py`.
"""
from __future__ import annotations

import datetime
import os
import time
import socket

from typing import Any, Dict

import torch
import torch.distributed as dist

DEFAULT_TIMEOUT_S = 120.0
_TORCHRUN_VARS = ("RANK", "WORLD_SIZE", "MASTER_ADDR", "MASTER_PORT")


class RuntimeNotInitialized(RuntimeError):
    pass


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def init(backend: str = "gloo", timeout: float = DEFAULT_TIMEOUT_S, threads: int | None = 1,
         init_method: str | None = None, rank: int | None = None, world_size: int | None = None) -> None:
    """Join (or create) the robots' process group.

    backend: "gloo" (the exchange path needs it; CUDA models work, their messages are staged on CPU).
    timeout: seconds a robot waits for a neighbour's message before failing with an error that names it.
    threads: torch intra-op threads per robot process (1 by default: N robots share a small machine).
    init_method/rank/world_size: explicit rendezvous (tests); otherwise torchrun's environment is used.
    """
    if dist.is_initialized():
        return
    if threads is not None:
        torch.set_num_threads(int(threads))
    if timeout is None or timeout <= 0:
        raise ValueError(f"timeout must be a positive number of seconds, got {timeout!r}")
    kwargs: Dict[str, Any] = dict(backend=backend, timeout=datetime.timedelta(seconds=float(timeout)))
    if init_method is not None:
        kwargs.update(init_method=init_method, rank=rank, world_size=world_size)
    else:
        present = [v for v in _TORCHRUN_VARS if v in os.environ]
        if not present:  # plain `python script.py`: a team of one
            kwargs.update(init_method=f"tcp://127.0.0.1:{_free_port()}", rank=0, world_size=1)
        elif len(present) < len(_TORCHRUN_VARS):
            missing = sorted(set(_TORCHRUN_VARS) - set(present))
            raise RuntimeError(f"cd.init(): environment has {present} but lacks {missing}; "
                               "start robots with `torchrun --nproc_per_node N script.py`")
        else:
            kwargs.update(_attempt_store(float(timeout)))
    dist.init_process_group(**kwargs)
    _STATE["timeout"] = float(timeout)


_STATE = {"timeout": DEFAULT_TIMEOUT_S}


def _attempt_store(timeout: float) -> dict:
    """torchrun's store with a key prefix per restart attempt. A `--max-restarts` restart reuses the
    agent's store, and gloo would otherwise read the dead workers' addresses of the previous attempt
    (connectFullMesh: connection refused)."""
    rank, size = int(os.environ["RANK"]), int(os.environ["WORLD_SIZE"])
    agent_store = os.environ.get("TORCHELASTIC_USE_AGENT_STORE", "").lower() == "true"
    store = dist.TCPStore(os.environ["MASTER_ADDR"], int(os.environ["MASTER_PORT"]), size,
                          is_master=(rank == 0 and not agent_store),
                          timeout=datetime.timedelta(seconds=timeout))
    attempt = os.environ.get("TORCHELASTIC_RESTART_COUNT", "0")
    return {"store": dist.PrefixStore(f"cocol_dist/attempt_{attempt}", store), "rank": rank, "world_size": size}


def timeout() -> float:
    """Seconds a robot waits for a neighbour before raising."""
    return _STATE["timeout"]


def is_initialized() -> bool:
    return dist.is_initialized()


def _require():
    if not dist.is_initialized():
        raise RuntimeNotInitialized("the process group is not initialised: call cocol_dist.init() first")


def rank() -> int:
    _require()
    return dist.get_rank()


def world_size() -> int:
    _require()
    return dist.get_world_size()


def shutdown() -> None:
    """Leave the process group (safe to call twice). The robots first wait for each other, so none
    tears its connections down while a neighbour still talks to it."""
    if dist.is_initialized():
        try:
            if dist.get_world_size() > 1:
                dist.barrier()
                _all_left_barrier()
        except RuntimeError:  # a neighbour is already gone: leave anyway
            pass
        dist.destroy_process_group()


_SHUTDOWN_KEY = "cocol_dist/left_barrier"
_SHUTDOWN_POLL_S = 0.005


def _all_left_barrier() -> None:
    """Wait, through the rendezvous store, until every rank has returned from the final barrier: a
    gloo barrier can return on one rank while another is still finishing it, and tearing the group
    down then aborts that rank ("terminate called without an active exception"). A store that is
    already gone means its host saw every rank arrive, so leaving is safe."""
    store = dist.distributed_c10d._get_default_store()
    n = dist.get_world_size()
    deadline = time.monotonic() + timeout()
    try:
        store.add(_SHUTDOWN_KEY, 1)
        while store.add(_SHUTDOWN_KEY, 0) < n and time.monotonic() < deadline:
            time.sleep(_SHUTDOWN_POLL_S)
    except (RuntimeError, OSError):
        pass


def barrier() -> None:
    """Wait for every robot (setup only, e.g. while rank 0 downloads data); no-op for one robot."""
    if dist.is_initialized() and dist.get_world_size() > 1:
        dist.barrier()


def broadcast_int(value: int, src: int = 0) -> int:
    """Rank `src`'s integer on every rank (setup only; a team of one returns `value`)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return value
    t = torch.tensor([value], dtype=torch.int64)
    dist.broadcast(t, src)
    return int(t.item())


def allreduce_min_int(value: int) -> int:
    """The smallest of the ranks' integers, on every rank (setup only, e.g. the common checkpoint)."""
    if not dist.is_initialized() or dist.get_world_size() == 1:
        return value
    t = torch.tensor([value], dtype=torch.int64)
    dist.all_reduce(t, op=dist.ReduceOp.MIN)
    return int(t.item())
