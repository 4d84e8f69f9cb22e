"""Start a team of robots: a thin wrapper over torchrun (`python -m torch.distributed.run`).

Each robot is one OS process; torchrun starts them, sets RANK/WORLD_SIZE/MASTER_ADDR/MASTER_PORT, and
`cocol_dist.init()` reads those. This module only builds torchrun's command line and environment:

    torchrun_command("examples/quadratic.py", ["--algorithm", "cocol"], robots=5)
    # [python, -m, torch.distributed.run, --standalone, --nproc_per_node, 5, examples/quadratic.py, ...]

One machine with no port given uses `--standalone` (torchrun picks a free port, so several teams can run
side by side). Otherwise the static rendezvous `--nnodes --node_rank --master_addr --master_port` is used,
or torchrun's c10d rendezvous when `rdzv="HOST:PORT"` is given. `robots` is the number of robots on *this*
machine (torchrun's `--nproc_per_node`); the team has `nnodes * robots` robots.
"""
from __future__ import annotations

import os
import subprocess
import sys
from typing import Dict, List, Mapping, Optional, Sequence

__all__ = ["DEFAULT_MASTER_PORT", "torchrun_command", "launch_env", "launch"]

#: torchrun's own default; used when several machines are named but no port is given
DEFAULT_MASTER_PORT = 29500


def _int(value, name: str, minimum: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ValueError(f"{name} must be an integer, got {value!r}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return value


def _port(value, name: str) -> int:
    value = _int(value, name, 1)
    if value > 65535:
        raise ValueError(f"{name} must be a TCP port (1-65535), got {value}")
    return value


def _check_rdzv(rdzv: str) -> str:
    host, sep, port = str(rdzv).rpartition(":")
    if not sep or not host or not port.isdigit() or not 1 <= int(port) <= 65535:
        raise ValueError(f"rdzv must be HOST:PORT (e.g. 10.0.0.1:29400), got {rdzv!r}")
    return str(rdzv)


def _check_ifname(ifname: Optional[str]) -> Optional[str]:
    if ifname is not None and (not isinstance(ifname, str) or not ifname or any(c.isspace() for c in ifname)):
        raise ValueError(f"ifname must be a network interface name such as eth0, got {ifname!r}")
    return ifname


def torchrun_command(script: str, script_args: Sequence[str] = (), robots: int = 1, nnodes: int = 1,
                     node_rank: int = 0, master_addr: str = "127.0.0.1", master_port: Optional[int] = None,
                     rdzv: Optional[str] = None, max_restarts: int = 0, ifname: Optional[str] = None,
                     python: str = sys.executable) -> List[str]:
    """The torchrun command line that starts `robots` robot processes running `script` on this machine.

    master_port: None means "no port requested": a single machine then uses `--standalone` (a free port),
    several machines use DEFAULT_MASTER_PORT (29500). Giving a port always selects the static rendezvous.
    rdzv: "HOST:PORT" of a c10d rendezvous (torchrun's `--rdzv_backend c10d --rdzv_endpoint`), instead of
    master_addr/master_port.
    ifname: not part of the command (gloo reads it from GLOO_SOCKET_IFNAME, see `launch_env`); it is
    accepted and checked here so both functions take the same arguments.
    Raises ValueError, with one line naming the problem, for bad arguments or a missing script.
    """
    robots = _int(robots, "robots", 1)
    nnodes = _int(nnodes, "nnodes", 1)
    node_rank = _int(node_rank, "node_rank", 0)
    if node_rank >= nnodes:
        raise ValueError(f"node_rank must be < nnodes: got node_rank={node_rank} with nnodes={nnodes} "
                         f"(machines are numbered 0..{nnodes - 1})")
    max_restarts = _int(max_restarts, "max_restarts", 0)
    if master_port is not None:
        master_port = _port(master_port, "master_port")
    if not master_addr or not isinstance(master_addr, str):
        raise ValueError(f"master_addr must be a host name or address, got {master_addr!r}")
    if rdzv is not None:
        rdzv = _check_rdzv(rdzv)
        if master_port is not None:
            raise ValueError("give either rdzv (HOST:PORT) or master_port, not both")
    _check_ifname(ifname)
    script = os.fspath(script)
    if not os.path.isfile(script):
        raise ValueError(f"script not found: {script}")

    cmd = [python, "-m", "torch.distributed.run"]
    if rdzv is not None:
        cmd += ["--nnodes", str(nnodes), "--node_rank", str(node_rank),
                "--rdzv_backend", "c10d", "--rdzv_endpoint", rdzv]
    elif nnodes == 1 and master_port is None:
        cmd += ["--standalone"]
    else:
        port = DEFAULT_MASTER_PORT if master_port is None else master_port
        cmd += ["--nnodes", str(nnodes), "--node_rank", str(node_rank),
                "--master_addr", master_addr, "--master_port", str(port)]
    cmd += ["--nproc_per_node", str(robots), "--max_restarts", str(max_restarts)]
    return cmd + [script] + [str(a) for a in script_args]


def launch_env(ifname: Optional[str] = None, base: Optional[Mapping[str, str]] = None) -> Dict[str, str]:
    """Environment for torchrun and its robots: `base` (default os.environ) plus

    OMP_NUM_THREADS=1 unless already set (one torch thread per robot: N robots share a small machine),
    GLOO_SOCKET_IFNAME=ifname when given (the network interface gloo uses between machines).
    """
    env = dict(os.environ if base is None else base)
    env.setdefault("OMP_NUM_THREADS", "1")
    ifname = _check_ifname(ifname)
    if ifname is not None:
        env["GLOO_SOCKET_IFNAME"] = ifname
    return env


def launch(script: str, script_args: Sequence[str] = (), robots: int = 1, nnodes: int = 1, node_rank: int = 0,
           master_addr: str = "127.0.0.1", master_port: Optional[int] = None, rdzv: Optional[str] = None,
           max_restarts: int = 0, ifname: Optional[str] = None, python: str = sys.executable) -> int:
    """Run the torchrun command (see `torchrun_command`) and return its exit code.

    A robot killed by a signal makes torchrun fail with a non-zero code; torchrun itself killed by signal
    S gives 128 + S, as a shell would report it. Ctrl-C reaches torchrun too (same process group), so it
    is given time to stop its robots before it is killed.
    """
    cmd = torchrun_command(script, script_args, robots=robots, nnodes=nnodes, node_rank=node_rank,
                           master_addr=master_addr, master_port=master_port, rdzv=rdzv,
                           max_restarts=max_restarts, ifname=ifname, python=python)
    proc = subprocess.Popen(cmd, env=launch_env(ifname))
    try:
        rc = proc.wait()
    except KeyboardInterrupt:
        try:
            rc = proc.wait(timeout=30)
        except (subprocess.TimeoutExpired, KeyboardInterrupt):
            proc.kill()
            rc = proc.wait()
    return 128 - rc if rc < 0 else rc
