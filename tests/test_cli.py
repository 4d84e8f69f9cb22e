"""`cocol-dist` command line: algorithms, topology, info, run (dry run and errors)."""
import math
import re
import subprocess
import sys
from pathlib import Path

import pytest
from click.testing import CliRunner

import cocol_dist as cd
from cocol_dist import launcher
from cocol_dist.cli import main

ROOT = Path(__file__).resolve().parents[1]
DEMO = str(ROOT / "examples" / "quadratic.py")


def invoke(*args):
    return CliRunner().invoke(main, list(args), prog_name="cocol-dist")


def assert_one_line_error(result, *fragments):
    assert result.exit_code != 0
    text = result.output.strip()
    assert "Traceback" not in text and not isinstance(result.exception, (ValueError, cd.TopologyError))
    assert text.count("\n") == 0 and text.startswith("Error: "), text
    for f in fragments:
        assert f in text


def test_help_lists_commands():
    result = invoke("--help")
    assert result.exit_code == 0
    for command in ("run", "algorithms", "topology", "info"):
        assert command in result.output


def test_algorithms_table_shows_names_and_defaults():
    result = invoke("algorithms")
    assert result.exit_code == 0, result.output
    lines = result.output.splitlines()
    assert lines[0].split()[:2] == ["algorithm", "inner"]
    rows = {line.split()[0]: line for line in lines[1:]}
    assert set(rows) == set(cd.ALGORITHMS)
    for name, cls in cd.ALGORITHMS.items():
        assert (cls.default_inner or "-") in rows[name].split()
        for hp, h in cls.hyperparameters.items():
            assert f"{hp}={h.default!r}" in rows[name]
    assert "local_steps=5" in rows["kgt"] and "mu=0.1" in rows["cocol"]


def test_algorithms_verbose_explains_hyperparameters():
    result = invoke("algorithms", "-v")
    assert result.exit_code == 0
    for cls in cd.ALGORITHMS.values():
        for hp, h in cls.hyperparameters.items():
            assert f"{hp} = {h.default!r}: {h.doc}" in result.output


def field(output, name):
    line, = [l for l in output.splitlines() if l.strip().startswith(name)]
    return line.strip()[len(name):].strip()


def test_topology_ring():
    result = invoke("topology", "ring", "5")
    assert result.exit_code == 0, result.output
    out = result.output
    assert field(out, "nodes") == "5" and field(out, "edges") == "5" and field(out, "degree") == "2"
    lam2 = float(field(out, "algebraic connectivity (λ₂)").split()[0])
    assert lam2 == pytest.approx(2 - 2 * math.cos(2 * math.pi / 5), abs=1e-6)
    assert field(out, "Metropolis weight, edge") == "0.333333"
    assert field(out, "Metropolis weight, self") == "0.333333"


def test_topology_complete():
    out = invoke("topology", "complete", "4").output
    assert field(out, "edges") == "6" and field(out, "degree") == "3"
    assert float(field(out, "algebraic connectivity (λ₂)").split()[0]) == pytest.approx(4.0)
    assert field(out, "Metropolis weight, edge") == "0.25"


def test_topology_random_hits_fiedler_window():
    result = invoke("topology", "random", "10", "--fiedler", "1.0", "--tol", "0.01", "--seed", "3")
    assert result.exit_code == 0, result.output
    out = result.output
    lam2 = float(field(out, "algebraic connectivity (λ₂)").split()[0])
    assert 0.99 <= lam2 <= 1.01
    graph = cd.topology.random_geometric(10, fiedler=1.0, tol=0.01, seed=3)
    assert int(field(out, "edges")) == graph.number_of_edges()
    lo, hi = (float(x) for x in field(out, "degree").split(" .. "))
    assert (lo, hi) == (min(d for _, d in graph.degree()), max(d for _, d in graph.degree()))
    assert invoke("topology", "random", "10", "--seed", "3").output == out  # deterministic


@pytest.mark.parametrize("args, fragment", [
    (["topology", "ring", "0"], "n must be >= 1, got 0"),
    (["topology", "random", "3", "--fiedler", "50"], "unattainable"),
])
def test_topology_bad_input_is_one_line_error(args, fragment):
    assert_one_line_error(invoke(*args), fragment)


def test_topology_unknown_kind_is_usage_error():
    result = invoke("topology", "star", "5")
    assert result.exit_code == 2 and "Traceback" not in result.output and "'star'" in result.output


def test_info():
    import networkx
    import numpy
    import torch

    result = invoke("info")
    assert result.exit_code == 0, result.output
    out = result.output
    for name, version in [("cocol_dist", cd.__version__), ("torch", torch.__version__),
                          ("networkx", networkx.__version__), ("numpy", numpy.__version__)]:
        assert re.search(rf"^{name}\s+{re.escape(version)}$", out, re.M), out
    assert re.search(r"^python\s+\d+\.\d+", out, re.M)
    expected = "available" if torch.distributed.is_gloo_available() else "NOT available"
    assert re.search(rf"^gloo\s+{expected}", out, re.M)


def test_run_dry_run_passes_script_args_through():
    result = invoke("run", "--robots", "3", "--dry-run", DEMO, "--algorithm", "cocol", "--robots", "9")
    assert result.exit_code == 0, result.output
    cmd = result.output.split()
    # options after SCRIPT belong to the script, even ones named like ours
    assert cmd == launcher.torchrun_command(DEMO, ["--algorithm", "cocol", "--robots", "9"], robots=3)


def test_run_dry_run_multi_node():
    result = invoke("run", "-n", "2", "--nnodes", "2", "--node-rank", "1", "--master-addr", "10.0.0.1",
                    "--master-port", "29601", "--max-restarts", "1", "--ifname", "eth0", "--dry-run", DEMO)
    assert result.exit_code == 0, result.output
    words = result.output.split()
    assert words[0] == "GLOO_SOCKET_IFNAME=eth0"
    assert words[1:] == launcher.torchrun_command(DEMO, [], robots=2, nnodes=2, node_rank=1,
                                                  master_addr="10.0.0.1", master_port=29601, max_restarts=1)


def test_run_forwards_exit_code_and_arguments(monkeypatch):
    seen = {}

    def fake_launch(script, script_args, **kwargs):
        seen.update(script=script, script_args=script_args, **kwargs)
        return 7

    monkeypatch.setattr(launcher, "launch", fake_launch)
    result = invoke("run", "--robots", "4", "--ifname", "wlan0", DEMO, "--algorithm", "kgt", "-x")
    assert result.exit_code == 7
    assert seen["script"] == DEMO and list(seen["script_args"]) == ["--algorithm", "kgt", "-x"]
    assert seen["robots"] == 4 and seen["ifname"] == "wlan0" and seen["master_port"] is None


@pytest.mark.parametrize("args, fragment", [
    (["run", "--robots", "0", DEMO], "robots must be >= 1"),
    (["run", "--robots", "2", "--nnodes", "2", "--node-rank", "2", DEMO], "node_rank must be < nnodes"),
    (["run", "--robots", "2", "no_such_script.py"], "script not found: no_such_script.py"),
])
def test_run_bad_input_is_usage_error(args, fragment):
    result = invoke(*args)
    assert result.exit_code == 2, result.output
    assert "Traceback" not in result.output
    assert f"Error: {fragment}" in result.output


def test_python_dash_m():
    proc = subprocess.run([sys.executable, "-m", "cocol_dist", "--version"], capture_output=True, text=True,
                          timeout=60)
    assert proc.returncode == 0 and cd.__version__ in proc.stdout


def test_console_script_entry_point():
    from importlib.metadata import entry_points

    eps = [ep for ep in entry_points(group="console_scripts") if ep.name == "cocol-dist"]
    assert eps and eps[0].value == "cocol_dist.cli:main" and eps[0].load() is main


def test_floorplan_writes_a_plan_paths_and_a_picture_that_train_reads(tmp_path):
    from cocol_dist.data import floorplan as fp, trajectories as tr
    result = CliRunner().invoke(main, ["floorplan", "--out", str(tmp_path), "--robots", "3", "--scenario", "high",
                                       "--scans-per-robot", "300"])
    assert result.exit_code == 0, result.output
    assert "--trajectories" in result.output and (tmp_path / "world.png").stat().st_size > 0
    assert fp.load_floorplan(tmp_path / "floorplan.png").shape == (400, 540)
    assert len(tr.load_waypoints(tmp_path / "trajectories")) == 3


def test_floorplan_and_maps_name_a_missing_file(tmp_path):
    result = CliRunner().invoke(main, ["floorplan", "--out", str(tmp_path), "--floorplan", str(tmp_path / "no.png")])
    assert result.exit_code != 0 and "no.png" in result.output
    result = CliRunner().invoke(main, ["maps", str(tmp_path / "norun"), "--out", str(tmp_path / "m.png")])
    assert result.exit_code != 0 and "norun" in result.output
