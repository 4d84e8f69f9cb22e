"""cocol_dist.launcher: torchrun command construction, validation, environment, and one real team."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from cocol_dist import launcher

ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "examples" / "quadratic.py")
PY = "/usr/bin/python-test"


def flags(cmd):
    """torchrun's own arguments: everything between `-m torch.distributed.run` and the script."""
    assert cmd[:3] == [PY, "-m", "torch.distributed.run"]
    return cmd[3:cmd.index(DEMO)]


def opt(cmd, name):
    f = flags(cmd)
    return f[f.index(name) + 1]


def test_single_node_is_standalone():
    cmd = launcher.torchrun_command(DEMO, ["--algorithm", "cocol", "--rounds", "5"], robots=5, python=PY)
    assert "--standalone" in flags(cmd)
    assert opt(cmd, "--nproc_per_node") == "5"
    assert opt(cmd, "--max_restarts") == "0"
    for absent in ("--nnodes", "--master_port", "--master_addr", "--rdzv_endpoint"):
        assert absent not in cmd
    assert cmd[cmd.index(DEMO):] == [DEMO, "--algorithm", "cocol", "--rounds", "5"]


def test_single_node_with_explicit_port_uses_static_rendezvous():
    cmd = launcher.torchrun_command(DEMO, [], robots=2, master_port=29611, python=PY)
    assert "--standalone" not in cmd
    assert (opt(cmd, "--nnodes"), opt(cmd, "--node_rank")) == ("1", "0")
    assert (opt(cmd, "--master_addr"), opt(cmd, "--master_port")) == ("127.0.0.1", "29611")


def test_multi_node_flags_pass_through():
    cmd = launcher.torchrun_command(DEMO, ["--rounds", "3"], robots=4, nnodes=3, node_rank=2,
                                    master_addr="10.0.0.1", max_restarts=2, ifname="eth0", python=PY)
    assert "--standalone" not in cmd
    assert opt(cmd, "--nnodes") == "3"
    assert opt(cmd, "--node_rank") == "2"
    assert opt(cmd, "--master_addr") == "10.0.0.1"
    assert opt(cmd, "--master_port") == str(launcher.DEFAULT_MASTER_PORT) == "29500"
    assert opt(cmd, "--nproc_per_node") == "4"
    assert opt(cmd, "--max_restarts") == "2"
    assert "eth0" not in cmd  # the interface travels in the environment
    assert cmd[-3:] == [DEMO, "--rounds", "3"]


def test_rdzv_endpoint():
    cmd = launcher.torchrun_command(DEMO, [], robots=2, nnodes=2, node_rank=1, rdzv="10.0.0.1:29400", python=PY)
    assert opt(cmd, "--rdzv_backend") == "c10d"
    assert opt(cmd, "--rdzv_endpoint") == "10.0.0.1:29400"
    assert (opt(cmd, "--nnodes"), opt(cmd, "--node_rank")) == ("2", "1")
    assert "--master_addr" not in cmd and "--standalone" not in cmd


def test_torchrun_parses_our_command():
    """The flags are real torchrun flags (torchrun's own parser, no processes started)."""
    from torch.distributed.run import get_args_parser

    cmd = launcher.torchrun_command(DEMO, ["--algorithm", "kgt"], robots=3, nnodes=2, node_rank=1,
                                    master_addr="10.0.0.2", master_port=29612, max_restarts=1, python=PY)
    args = get_args_parser().parse_args(cmd[3:])
    assert (args.nnodes, args.node_rank, args.nproc_per_node) == ("2", 1, "3")
    assert (args.master_addr, args.master_port, args.max_restarts) == ("10.0.0.2", 29612, 1)
    assert args.training_script == DEMO and args.training_script_args == ["--algorithm", "kgt"]
    assert get_args_parser().parse_args(launcher.torchrun_command(DEMO, [], robots=2, python=PY)[3:]).standalone


@pytest.mark.parametrize("kwargs, message", [
    (dict(robots=0), "robots must be >= 1, got 0"),
    (dict(robots=2, nnodes=0), "nnodes must be >= 1"),
    (dict(robots=2, nnodes=2, node_rank=2), "node_rank must be < nnodes"),
    (dict(robots=2, node_rank=-1), "node_rank must be >= 0"),
    (dict(robots=2, master_port=70000), "master_port must be a TCP port"),
    (dict(robots=2, max_restarts=-1), "max_restarts must be >= 0"),
    (dict(robots=2, nnodes=2, rdzv="10.0.0.1"), "rdzv must be HOST:PORT"),
    (dict(robots=2, rdzv="h:29400", master_port=29500), "either rdzv"),
    (dict(robots=2, ifname="eth 0"), "ifname must be"),
    (dict(robots="3"), "robots must be an integer"),
])
def test_validation_errors_are_one_line(kwargs, message):
    with pytest.raises(ValueError) as err:
        launcher.torchrun_command(DEMO, [], **kwargs)
    assert message in str(err.value) and "\n" not in str(err.value)


def test_missing_script(tmp_path):
    with pytest.raises(ValueError, match="script not found: .*nope.py"):
        launcher.torchrun_command(str(tmp_path / "nope.py"), [], robots=2)
    with pytest.raises(ValueError, match="script not found"):
        launcher.torchrun_command(str(tmp_path), [], robots=2)  # a directory is not a script


class FakePopen:
    """Stands in for subprocess.Popen inside launcher.launch: records the call, returns `rc`."""
    calls = []
    rc = 0

    def __init__(self, cmd, env=None):
        FakePopen.calls.append((cmd, env))

    def wait(self, timeout=None):
        return FakePopen.rc


@pytest.fixture
def fake_popen(monkeypatch):
    FakePopen.calls, FakePopen.rc = [], 0
    monkeypatch.setattr(launcher.subprocess, "Popen", FakePopen)
    return FakePopen


def test_launch_env_defaults(fake_popen, monkeypatch):
    monkeypatch.delenv("OMP_NUM_THREADS", raising=False)
    monkeypatch.delenv("GLOO_SOCKET_IFNAME", raising=False)
    monkeypatch.setenv("COCOL_TEST_MARKER", "kept")
    assert launcher.launch(DEMO, ["--rounds", "1"], robots=2) == 0
    (cmd, env), = fake_popen.calls
    assert cmd == launcher.torchrun_command(DEMO, ["--rounds", "1"], robots=2)
    assert env["OMP_NUM_THREADS"] == "1"
    assert "GLOO_SOCKET_IFNAME" not in env
    assert env["COCOL_TEST_MARKER"] == "kept"


def test_launch_env_keeps_user_threads_and_sets_ifname(fake_popen, monkeypatch):
    monkeypatch.setenv("OMP_NUM_THREADS", "4")
    launcher.launch(DEMO, [], robots=2, nnodes=2, node_rank=1, master_addr="10.0.0.1", ifname="eth1")
    (cmd, env), = fake_popen.calls
    assert env["OMP_NUM_THREADS"] == "4"
    assert env["GLOO_SOCKET_IFNAME"] == "eth1"
    assert os.environ.get("GLOO_SOCKET_IFNAME") != "eth1"  # the caller's environment is untouched


@pytest.mark.parametrize("rc, expected", [(0, 0), (1, 1), (3, 3), (-15, 143)])
def test_launch_forwards_exit_code(fake_popen, rc, expected):
    fake_popen.rc = rc
    assert launcher.launch(DEMO, [], robots=1) == expected


def test_launch_validates_before_starting(fake_popen):
    with pytest.raises(ValueError, match="node_rank"):
        launcher.launch(DEMO, [], robots=2, nnodes=2, node_rank=5)
    assert fake_popen.calls == []


ROUND_LINE = re.compile(r"round\s+(\d+)\s+max ‖θᵢ − θ\*‖ = ([0-9.eE+-]+)")


def test_three_robots_end_to_end():
    """A real team: `cocol-dist run --robots 3` starts torchrun (standalone: a free port), K-GT converges."""
    rounds = 40  # K-GT on a 3-ring reaches ~3e-3 by round 40 (8e-2 at round 20)
    env = dict(os.environ, PYTHONIOENCODING="utf-8")
    proc = subprocess.run([sys.executable, "-m", "cocol_dist", "run", "--robots", "3", DEMO,
                           "--algorithm", "kgt", "--rounds", str(rounds)],
                          cwd=ROOT, env=env, capture_output=True, text=True, encoding="utf-8", timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.startswith("3 robots, kgt on ring"), proc.stdout
    found = [(int(r), float(d)) for r, d in ROUND_LINE.findall(proc.stdout)]
    assert found and found[-1][0] == rounds, proc.stdout
    distances = [d for _, d in found]
    assert distances == sorted(distances, reverse=True), proc.stdout
    assert distances[-1] < 1e-2, proc.stdout
