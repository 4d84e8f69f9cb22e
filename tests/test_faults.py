"""Faults: a robot killed mid-run and restarted by torchrun, resume, bad checkpoints, NaN, lossy links."""
import json
import os
import subprocess
import sys
import time

import numpy as np
import psutil
import pytest
import torch

import cocol_dist as cd
from cocol_dist import runner
from cocol_dist.tasks.mnist import MNISTTask
from harness import run_group
from synthetic import write_mnist_test_set

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VOLATILE = ("wall_time", "communication_seconds")


@pytest.fixture(scope="module")
def mnist_dir(tmp_path_factory):
    return write_mnist_test_set(tmp_path_factory.mktemp("mnist"), per_class=40, seed=2)


def rows(out):
    return [{k: v for k, v in json.loads(line).items() if k not in VOLATILE} for line in open(os.path.join(out, "log.jsonl"))]


def models(out, n):
    return [torch.load(os.path.join(out, "models", f"robot{i}.pt")) for i in range(n)]


def same_models(a, b):
    return all(torch.equal(x[k], y[k]) for x, y in zip(a, b) for k in x)


def _flags(mnist_dir, out, rounds=30):
    return ["examples/mnist.py", "--split", "iid", "--algorithm", "cocol", "--rounds", str(rounds), "--eval-every", "5",
            "--checkpoint-every", "5", "--resume", "--data-dir", mnist_dir, "--no-progress", "--out", out,
            "--timeout", "20"]


def _torchrun(n, flags, restarts):
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", str(n),
            "--max-restarts", str(restarts), "--monitor-interval", "0.5"] + flags


def test_a_killed_robot_restarts_from_the_common_checkpoint_and_the_run_is_unchanged(mnist_dir, tmp_path):
    n = 3
    straight, faulty = str(tmp_path / "straight"), str(tmp_path / "faulty")
    env = dict(os.environ, OMP_NUM_THREADS="1")
    subprocess.run(_torchrun(n, _flags(mnist_dir, straight), 0), cwd=ROOT, env=env, check=True, timeout=240,
                   capture_output=True)
    proc = subprocess.Popen(_torchrun(n, _flags(mnist_dir, faulty), 1), cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    killed = False
    deadline = time.monotonic() + 240
    while not killed and time.monotonic() < deadline and proc.poll() is None:
        ckpt = os.path.join(faulty, "checkpoints", "robot1")
        if os.path.isdir(ckpt) and any(f.startswith("round10") for f in os.listdir(ckpt)):
            for child in psutil.Process(proc.pid).children(recursive=True):
                try:
                    if child.environ().get("RANK") == "1":
                        child.kill()  # robot 1 dies between checkpoints
                        killed = True
                except psutil.Error:
                    pass
        time.sleep(0.05)
    out, _ = proc.communicate(timeout=240)
    assert killed, "the run ended before robot 1 could be killed"
    assert proc.returncode == 0, out[-3000:]
    assert "resumed at round" in out
    assert rows(faulty) == rows(straight)  # no duplicated or missing row, same values
    assert same_models(models(faulty, n), models(straight, n))


def _crash_then_resume(mnist_dir, out, crash_at):
    argv = _flags(mnist_dir, out)[1:] + ["--backend", "sim", "--robots", "4"]
    session = runner.Session(MNISTTask(), runner.build_parser(MNISTTask()).parse_args(argv))
    original = session.train_round

    def failing():
        if session.round == crash_at:
            raise RuntimeError("simulated crash")
        original()
    session.train_round = failing
    with pytest.raises(RuntimeError, match="simulated crash"):
        session.run()
    session.log.close()
    return runner.run(MNISTTask(), argv)


def test_simulated_team_resumes_from_its_checkpoint_without_duplicated_rows(mnist_dir, tmp_path):
    straight, crashed = str(tmp_path / "s"), str(tmp_path / "c")
    runner.run(MNISTTask(), _flags(mnist_dir, straight)[1:] + ["--backend", "sim", "--robots", "4"])
    _crash_then_resume(mnist_dir, crashed, crash_at=17)  # checkpoint 15 is the last before the crash
    assert [r["round"] for r in rows(crashed)] == list(range(0, 31, 5))
    assert rows(crashed) == rows(straight)
    assert same_models(models(crashed, 4), models(straight, 4))
    assert sorted(os.listdir(os.path.join(crashed, "checkpoints", "team"))) == ["round20.pt", "round25.pt"]


def test_resume_refuses_a_checkpoint_of_another_configuration(mnist_dir, tmp_path):
    out = str(tmp_path / "r")
    base = _flags(mnist_dir, out, rounds=10)[1:] + ["--backend", "sim", "--robots", "3"]
    runner.run(MNISTTask(), base)
    with pytest.raises(SystemExit, match=r"another configuration \(differs in: algorithm"):
        runner.run(MNISTTask(), [a if a != "cocol" else "dinno" for a in base])


def _nan_robot(rank, n):
    theta = torch.nn.Parameter(torch.ones(3))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1)
    for k in range(3):
        opt.zero_grad()
        loss = theta.sum() * (float("nan") if (k == 2 and rank == 1) else 1.0)
        loss.backward()
        opt.step()


def test_non_finite_parameters_stop_with_rank_and_round():
    errors = run_group(_nan_robot, 3, comm_timeout=5, expect_failure=True)
    name, msg = errors[1]
    assert name == "FloatingPointError" and "rank 1, round 2: non-finite values in parameters" in msg


def test_unreliable_links_are_seeded_identical_and_drop_about_p():
    base = cd.topology.complete(8)
    a, b = cd.topology.unreliable(base, 0.3, seed=5), cd.topology.unreliable(base, 0.3, seed=5)
    assert all(sorted(a(r).edges()) == sorted(b(r).edges()) for r in range(20))
    kept = np.mean([a(r).number_of_edges() / base.number_of_edges() for r in range(300)])
    assert kept == pytest.approx(0.7, abs=0.03)
    assert sorted(cd.topology.unreliable(base, 0.0)(3).edges()) == sorted(base.edges())
    assert sorted(a(1).edges()) != sorted(a(2).edges())
    with pytest.raises(cd.TopologyError, match=r"in \[0, 1\)"):
        cd.topology.unreliable(base, 1.0)


def test_link_failure_flag_cuts_the_traffic_and_training_goes_on(mnist_dir, tmp_path):
    def final(p):
        out = str(tmp_path / f"p{p}")
        runner.run(MNISTTask(), ["--split", "iid", "--rounds", "20", "--eval-every", "10", "--data-dir", mnist_dir,
                                 "--no-progress", "--backend", "sim", "--robots", "6", "--topology", "complete",
                                 "--link-failure", str(p), "--out", out])
        return rows(out)[-1]
    full, lossy = final(0.0), final(0.5)
    assert lossy["bytes"] < 0.65 * full["bytes"] and lossy["round"] == 20
    assert np.isfinite(lossy["loss_mean"])


@pytest.mark.parametrize("extra,text", [
    (["--rounds", "0"], "--rounds, --eval-every and --threads must be >= 1"),
    (["--threads", "0"], "--rounds, --eval-every and --threads must be >= 1"),
    (["--link-failure", "1.5"], "link failure probability must be in [0, 1)"),
])
def test_bad_run_flags_end_with_one_line(mnist_dir, tmp_path, extra, text):
    argv = ["--backend", "sim", "--robots", "3", "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--out", str(tmp_path / "x"), "--rounds", "2"] + extra
    with pytest.raises(SystemExit, match=text.replace("[", r"\[").replace(")", r"\)")):
        runner.run(MNISTTask(), argv)


def test_an_existing_run_directory_is_never_overwritten(mnist_dir, tmp_path):
    argv = ["--backend", "sim", "--robots", "3", "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--rounds", "2", "--out", str(tmp_path / "x")]
    runner.run(MNISTTask(), argv)
    before = open(tmp_path / "x" / "log.jsonl").read()
    with pytest.raises(SystemExit, match="already holds a run; choose another --out or pass --resume"):
        runner.run(MNISTTask(), argv)
    assert open(tmp_path / "x" / "log.jsonl").read() == before


def test_resume_without_a_common_checkpoint_is_named(mnist_dir, tmp_path):
    out = str(tmp_path / "r")
    runner.run(MNISTTask(), _flags(mnist_dir, out, rounds=10)[1:] + ["--backend", "sim", "--robots", "3"])
    team = os.path.join(out, "checkpoints", "team")
    for f in os.listdir(team):
        os.rename(os.path.join(team, f), os.path.join(team, f.replace("round", "round9")))  # a round nobody has
    session = runner.Session.__new__(runner.Session)
    session.checkpoints = runner.Checkpoints(out, "team")
    with pytest.raises(SystemExit, match="the robots have no common checkpoint"):
        session.checkpoints.load(5)


def test_non_finite_training_loss_stops_with_rank_and_round(mnist_dir, tmp_path):
    argv = ["--backend", "sim", "--robots", "3", "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--rounds", "3", "--out", str(tmp_path / "x"), "--lr", "1e30", "--inner", "sgd"]
    with pytest.raises(FloatingPointError, match=r"rank 0, round \d+: (training loss is|non-finite values)"):
        runner.run(MNISTTask(), argv)
