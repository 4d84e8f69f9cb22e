"""`cocol-dist` command line: algorithms, topology, info, run (dry run and errors)."""
import json
import math
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

import cocol_dist as cd
from cocol_dist import launcher
from cocol_dist.cli import main
from cocol_dist.errors import UsageError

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
    line, = [text for text in output.splitlines() if text.strip().startswith(name)]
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
    result = invoke("topology", "torus", "5")
    assert result.exit_code == 2 and "Traceback" not in result.output and "'torus'" in result.output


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


# -- the report's and the launcher's remaining bad input ---------------------------------------------------

def _run_dir(path, rows, config=None):
    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"algorithm": "cocol"} if config is None else config))
    (path / "log.jsonl").write_text("".join(r if isinstance(r, str) else json.dumps(r) + "\n" for r in rows))
    return str(path)


def test_report_names_what_is_wrong_with_a_run_directory(tmp_path):
    good = {"round": 0, "bytes": 0, "loss_mean": 1.0, "loss_min": 1.0, "loss_max": 1.0}
    a_file = tmp_path / "notes.txt"
    a_file.write_text("x")
    cases = [
        ([str(a_file)], f"Error: {a_file} is not a run directory"),
        ([_run_dir(tmp_path / "list", [good], config=[1, 2])],
         f"Error: {tmp_path / 'list' / 'config.json'}: expected a JSON object, got list"),
        ([_run_dir(tmp_path / "cut", ['{"round": 0, "loss_me'])],
         f"Error: {tmp_path / 'cut' / 'log.jsonl'} has no complete evaluations"),
        ([_run_dir(tmp_path / "nan", [dict(good, loss_mean=float("nan"))])],
         "Error: metric 'loss' has no finite values"),
        ([_run_dir(tmp_path / "bare", [{"round": 0, "bytes": 0}])],
         f"Error: {tmp_path / 'bare' / 'log.jsonl'} logs no metrics (no keys ending in _mean)"),
    ]
    for run_dirs, expected in cases:
        result = invoke("report", *run_dirs, "--out", str(tmp_path / "out"))
        assert result.exit_code == 1, result.output
        lines = [line for line in result.output.splitlines() if not line.startswith("Warning: ")]
        assert lines == [expected], result.output


def test_report_without_runs_or_matplotlib_says_so(tmp_path, monkeypatch):
    from cocol_dist import report as rep
    with pytest.raises(rep.ReportError, match="^no runs given$"):
        rep.report([], tmp_path / "out")
    run = _run_dir(tmp_path / "r", [{"round": 0, "bytes": 0, "accuracy_mean": 0.5, "accuracy_min": 0.5,
                                     "accuracy_max": 0.5}])
    monkeypatch.setitem(sys.modules, "matplotlib.backends.backend_agg", None)  # as if matplotlib were missing
    result = invoke("report", run, "--out", str(tmp_path / "out"))
    assert result.exit_code == 1 and result.output.strip() == "Error: plots need matplotlib: pip install matplotlib"


def test_run_with_an_empty_master_addr_is_a_usage_error():
    with pytest.raises(ValueError, match="^master_addr must be a host name or address, got ''$"):
        launcher.torchrun_command(DEMO, [], robots=2, nnodes=2, master_addr="")
    result = invoke("run", "--robots", "2", "--nnodes", "2", "--master-addr", "", "--dry-run", DEMO)
    assert result.exit_code == 2 and "Traceback" not in result.output
    assert "Error: master_addr must be a host name or address, got ''" in result.output


def test_floorplan_of_an_unsupported_mode_or_too_small_is_named(tmp_path):
    from PIL import Image
    Image.fromarray(np.zeros((20, 20), np.uint16)).save(tmp_path / "deep.png")  # a 16-bit grayscale PNG
    Image.fromarray(np.zeros((2, 2), np.uint8)).save(tmp_path / "tiny.png")
    for name, expected in (("deep.png", "image mode 'I;16' is not supported; save it as an 8-bit grayscale PNG "
                                        "(0 = free, 255 = wall)"),
                           ("tiny.png", "image of shape (2, 2) is too small")):
        result = invoke("floorplan", "--out", str(tmp_path / "o"), "--floorplan", str(tmp_path / name))
        assert result.exit_code == 1 and result.output.strip() == f"Error: floor plan {tmp_path / name}: {expected}"


# -- an example under torchrun: bad input is one line from rank 0, not one traceback per robot -------------

def _torchrun_mnist(tmp_path, n, flags):
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n), "--tee", "3",
           str(ROOT / "examples" / "mnist.py"), "--no-progress", "--out", str(tmp_path / "run"), *flags]
    return subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))


def _worker_lines(output):
    """Lines the robots printed (torchrun --tee prefixes them with [default<rank>]:)."""
    return [line for line in output.splitlines() if re.match(r"\[default\d+\]:", line)]


@pytest.mark.parametrize("case", ["flag", "data"])
def test_bad_input_under_torchrun_is_one_line_from_rank_0_and_exit_code_2(tmp_path, case):
    if case == "flag":  # a ValueError of the Python API, found before any process group starts
        flags, text = ["--lr", "-0.005"], "error: lr must be a positive number, got -0.005 (param group 0)"
    else:  # found by every robot after the group started: a damaged file in the user's own --data-dir
        from cocol_dist.data import mnist as data
        data.write_idx(tmp_path / data.TEST_IMAGES, np.zeros((20, 28, 28), np.uint8))
        data.write_idx(tmp_path / data.TEST_LABELS, np.arange(20, dtype=np.uint8) % 10)
        whole = (tmp_path / data.TEST_IMAGES).read_bytes()
        (tmp_path / data.TEST_IMAGES).write_bytes(whole[:len(whole) // 2])
        flags, text = ["--data-dir", str(tmp_path), "--split", "iid"], f"{tmp_path / data.TEST_IMAGES}: corrupt or " \
                                                                       "truncated gzip data"
    proc = _torchrun_mnist(tmp_path, 2, flags)
    lines = _worker_lines(proc.stdout + proc.stderr)
    assert [line.split(":", 1)[0] for line in lines] == ["[default0]"], lines  # one line, from rank 0 only
    assert lines[0].startswith("[default0]:error: ") and text in lines[0], lines
    assert "Traceback" not in "".join(lines)
    exit_codes = re.findall(r"exitcode\s*:\s*(-?\d+)", proc.stderr)  # torchrun's summary of its workers
    assert exit_codes and "2" in exit_codes and set(exit_codes) <= {"2", "-15"}, proc.stderr[-3000:]


# -- the quadratic demo shows what the README says, with its defaults --------------------------------------

def _demo_module():
    import importlib.util
    spec = importlib.util.spec_from_file_location("_quadratic_demo", DEMO)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_quadratic_demos_defaults_reach_machine_precision_and_show_dsgds_bias():
    """The demo's own defaults (5 robots on a ring), each algorithm on the simulated network (the same
    updates as the gloo robots, in one process): the tracking methods and allreduce end within 1e-13 of θ*,
    DSGD stays ≥ 0.1 away."""
    import torch
    from cocol_dist.quadratic import LeastSquares
    args = _demo_module().build_parser().parse_args([])
    assert (args.topology, args.rounds) == ("ring", 300)
    n = 5
    final = {}
    for algorithm in sorted(cd.ALGORITHMS):
        problem = LeastSquares.random(n, dim=args.dim, seed=args.seed)
        theta = torch.nn.Parameter(torch.zeros(n, args.dim, dtype=torch.float64))
        extra = {"inner": "sgd"} if algorithm in ("cocol", "dinno", "allreduce") else {}
        opt = cd.DecentralizedOptimizer([theta], algorithm=algorithm, topology=cd.topology.ring(n), lr=args.lr,
                                        network=cd.SimNetwork(n), **extra)
        while opt.round < args.rounds:
            opt.zero_grad()
            sum(problem.loss(i, theta[i]) for i in range(n)).backward()
            opt.step()
        final[algorithm] = float((theta.detach() - problem.optimum()).norm(dim=1).max())
    assert final.pop("dsgd") > 0.1, final
    assert max(final.values()) < 1e-13, final


def test_the_quadratic_demo_under_torchrun_prints_its_distances_and_its_timings():
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "5", DEMO]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240, cwd=ROOT,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert proc.returncode == 0, proc.stderr[-3000:]
    rows = re.findall(r"round\s+(\d+)\s+max ‖θᵢ − θ\*‖ = (\S+)\s+bytes sent by rank 0 = ([\d,]+)", proc.stdout)
    assert [int(r[0]) for r in rows] == list(range(25, 301, 25)), proc.stdout
    assert float(rows[-1][1]) < 1e-13, proc.stdout
    timing = re.search(r"start-up (\d+\.\d) s \(of which .*\); 300 rounds in (\d+\.\d) s", proc.stdout)
    assert timing, proc.stdout
    print(f"quadratic demo, 5 robots: start-up {timing.group(1)} s, rounds {timing.group(2)} s")


def test_the_quadratic_demos_bad_flags_are_one_line(capsys):
    demo = _demo_module()
    with pytest.raises(UsageError, match=r"argument --lr: expected a finite number, got 'nan'"):
        demo.build_parser().parse_args(["--lr", "nan"])
    with pytest.raises(SystemExit, match="--rounds must be >= 0, --dim and --print-every >= 1"):
        demo.check(demo.build_parser().parse_args(["--rounds", "-1"]))
    demo.check(demo.build_parser().parse_args(["--rounds", "0"]))  # a team's fixed cost (wire_bytes.py)
