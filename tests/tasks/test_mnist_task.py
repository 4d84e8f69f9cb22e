"""The MNIST example end to end on 10 real gloo ranks (small synthetic IDX data, a few rounds)."""
import json
import os

import numpy as np
import pytest
import torch

from cocol_dist.network import HEADER_BYTES
from cocol_dist.runner import run
from cocol_dist.tasks.mnist import MNISTConvNet, MNISTTask
from harness import run_group
from synthetic import write_mnist_test_set


def test_model_is_the_papers_cnn():
    model = MNISTConvNet()
    assert sum(p.numel() for p in model.parameters()) == 28440
    out = model(torch.zeros(2, 1, 28, 28))
    assert out.shape == (2, 10) and torch.allclose(out.exp().sum(1), torch.ones(2))


@pytest.fixture(scope="module")
def synthetic_mnist(tmp_path_factory):
    return write_mnist_test_set(tmp_path_factory.mktemp("mnist"), per_class=120, learnable=True)


def _robot(rank, n, argv):
    return run(MNISTTask(), argv)


ROUNDS = 30


def test_ten_robots_learn_and_log_the_schema(synthetic_mnist, tmp_path):
    out = tmp_path / "run"
    argv = ["--algorithm", "cocol", "--rounds", str(ROUNDS), "--eval-every", "10", "--data-dir", synthetic_mnist,
            "--out", str(out), "--no-progress", "--lr", "0.01", "--lr-final", "0.001"]
    run_group(_robot, 10, argv, timeout=240, comm_timeout=60)
    rows = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r["round"] for r in rows] == [0, 10, 20, 30]
    for key in ("steps", "gradient_evaluations", "bytes", "payload_bytes", "monitor_bytes", "wall_time",
                "consensus_error", "accuracy_mean", "accuracy_min", "accuracy_max", "loss_mean", "loss_min",
                "loss_max"):
        assert key in rows[-1], key
    assert len(rows[-1]["robots"]["accuracy"]) == 10
    assert rows[-1]["accuracy_mean"] > rows[0]["accuracy_mean"] + 0.3
    assert rows[-1]["loss_mean"] < rows[0]["loss_mean"]
    # every robot holds one class; bytes = 10 robots · 2 neighbours · rounds · (2 vectors · d · 4 + header)
    per_round = 10 * 2 * (2 * 28440 * 4 + HEADER_BYTES)
    assert [r["bytes"] for r in rows] == [per_round * r["round"] for r in rows]
    assert rows[-1]["gradient_evaluations"] == 2 * ROUNDS and rows[-1]["monitor_bytes"] > 0
    config = json.load(open(out / "config.json"))
    assert config["graph"]["algebraic_connectivity"] == pytest.approx(2 - 2 * np.cos(2 * np.pi / 10))
    assert config["data"]["classes_this_robot"] == [0] and "offline" in config["data"]["source"]
    assert config["optimizer"]["mu"] == 0.1 and config["optimizer"]["lr_final"] == 0.001
    assert sorted(os.listdir(out / "models")) == sorted(f"robot{i}.pt" for i in range(10))


def test_centralized_reference_logs_the_same_format(synthetic_mnist, tmp_path):
    out = tmp_path / "central"
    run_group(_robot, 1, ["--algorithm", "centralized", "--rounds", "10", "--eval-every", "5", "--data-dir",
                          synthetic_mnist, "--out", str(out), "--no-progress"], timeout=120)
    rows = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r["round"] for r in rows] == [0, 5, 10]
    assert rows[-1]["bytes"] == 0 and rows[-1]["accuracy_mean"] > 0.5
    assert len(rows[-1]["robots"]["accuracy"]) == 1


@pytest.mark.parametrize("argv,n,text", [
    (["--algorithm", "centralized"], 2, "centralized runs as one process"),
    (["--algorithm", "dsgt", "--mu", "0.1"], 1, "--mu does not apply to --algorithm dsgt"),
    (["--split", "one-class"], 3, "one-class split needs N dividing 10"),
    (["--data-dir", "/nonexistent/mnist"], 1, "no MNIST files in /nonexistent/mnist"),
])
def test_bad_runs_end_with_one_clear_line(synthetic_mnist, tmp_path, argv, n, text):
    base = ["--rounds", "1", "--no-progress", "--out", str(tmp_path / "r"), "--data-dir", synthetic_mnist]
    errors = run_group(_robot, n, base + argv, timeout=60, comm_timeout=10, expect_failure=True)
    name, msg = errors[0]
    assert name == "UsageError" and text in msg, msg
