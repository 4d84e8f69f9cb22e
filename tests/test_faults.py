"""Faults: a robot killed mid-run and restarted by torchrun, resume, bad checkpoints, NaN, lossy links."""
import json
import re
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
from cocol_dist.errors import UsageError
from cocol_dist.tasks.mnist import MNISTTask
from cocol_dist.timing import TIME_FIELDS
from harness import crash_then_resume, run_group
from synthetic import write_mnist_test_set

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
VOLATILE = TIME_FIELDS  # measured with a clock


@pytest.fixture(scope="module")
def mnist_dir(tmp_path_factory):
    return write_mnist_test_set(tmp_path_factory.mktemp("mnist"), per_class=40, seed=2)


def rows(out):
    return [{k: v for k, v in json.loads(line).items() if k not in VOLATILE}
            for line in open(os.path.join(out, "log.jsonl"))]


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
    return crash_then_resume(MNISTTask(), _flags(mnist_dir, out)[1:] + ["--backend", "sim", "--robots", "4"], crash_at)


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
    with pytest.raises(UsageError, match=r"another configuration \(differs in: algorithm"):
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
    with pytest.raises(UsageError, match=text.replace("[", r"\[").replace(")", r"\)")):
        runner.run(MNISTTask(), argv)


def test_an_existing_run_directory_is_never_overwritten(mnist_dir, tmp_path):
    argv = ["--backend", "sim", "--robots", "3", "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--rounds", "2", "--out", str(tmp_path / "x")]
    runner.run(MNISTTask(), argv)
    before = open(tmp_path / "x" / "log.jsonl").read()
    with pytest.raises(UsageError, match="already holds a run; choose another --out or pass --resume"):
        runner.run(MNISTTask(), argv)
    assert open(tmp_path / "x" / "log.jsonl").read() == before


def test_resume_without_a_common_checkpoint_is_named(mnist_dir, tmp_path):
    out = str(tmp_path / "r")
    runner.run(MNISTTask(), _flags(mnist_dir, out, rounds=10)[1:] + ["--backend", "sim", "--robots", "3"])
    team = os.path.join(out, "checkpoints", "team")
    for f in os.listdir(team):
        os.rename(os.path.join(team, f), os.path.join(team, f.replace("round", "round9")))  # a round nobody has
    with pytest.raises(UsageError, match="the robots have no common checkpoint"):
        runner.Checkpoints(out, "team").load(5, config={})


def test_non_finite_training_loss_stops_with_rank_and_round(mnist_dir, tmp_path):
    argv = ["--backend", "sim", "--robots", "3", "--split", "iid", "--data-dir", mnist_dir, "--no-progress",
            "--rounds", "3", "--out", str(tmp_path / "x"), "--lr", "1e30", "--inner", "sgd"]
    with pytest.raises(FloatingPointError, match=r"rank 0, round \d+: (training loss is|non-finite values)"):
        runner.run(MNISTTask(), argv)


# -- setup failures stop the whole team at once ---------------------------------------------------------

def _mnist_robot(rank, n, argvs):
    return runner.run(MNISTTask(), argvs[rank])


def test_a_setup_error_on_one_robot_stops_every_robot_at_once_with_its_message(mnist_dir, tmp_path):
    """Robot 1 alone lacks its data (its machine's --data-dir is wrong): before, robots 0 and 2 went on and
    waited for it until the timeout; now every robot stops at once with robot 1's line."""
    base = ["--split", "iid", "--rounds", "2", "--no-progress", "--out", str(tmp_path / "r")]
    argvs = [base + ["--data-dir", mnist_dir if r != 1 else str(tmp_path / "nowhere")] for r in range(3)]
    t0 = time.monotonic()
    errors = run_group(_mnist_robot, 3, argvs, timeout=120, comm_timeout=60, expect_failure=True)
    assert time.monotonic() - t0 < 45  # far below the 60 s a waiting robot would need to give up
    assert sorted(errors) == [0, 1, 2]
    for name, msg in errors.values():
        assert name == "UsageError" and msg.startswith(f"no MNIST files in {tmp_path / 'nowhere'}"), msg


def test_a_failed_required_download_on_rank_0_does_not_leave_the_others_waiting(tmp_path, monkeypatch):
    """--download: rank 0 downloads while the others wait in a barrier. When the download failed, rank 0
    left without reaching it, and the others waited out the timeout."""
    from cocol_dist.data import mnist as data

    def offline(cache, *args, **kwargs):  # what download() raises without internet (all mirrors fail)
        raise data.MNISTError(f"could not download {data.TRAIN_IMAGES} into {cache}: https://…: [Errno -3] "
                              "Temporary failure in name resolution (needs internet; offline, pass --data-dir …)")
    monkeypatch.setattr(data, "download", offline)
    monkeypatch.setenv("COCOL_DIST_DATA", str(tmp_path / "cache"))
    argv = ["--split", "iid", "--rounds", "2", "--no-progress", "--out", str(tmp_path / "r"), "--download"]
    t0 = time.monotonic()
    errors = run_group(_mnist_robot, 3, [argv] * 3, timeout=120, comm_timeout=60, expect_failure=True)
    assert time.monotonic() - t0 < 45
    assert sorted(errors) == [0, 1, 2]
    for name, msg in errors.values():
        assert name == "UsageError" and msg.startswith("could not download"), msg


# -- messages that are not what the receiver expects (real gloo, a sender that writes a bad header) ------

def _bad_sender(rank, n, fault):
    """Rank 1 writes a bad header or hello (as another program, or a broken robot, would); rank 0 runs an
    ordinary optimizer and must name what it received instead of misreading it."""
    from cocol_dist import network
    if rank == 1 and fault == "foreign":
        network.pack_header = lambda *a, **k: torch.full((network.HEADER_BYTES,), 0xAB, dtype=torch.uint8)
    if rank == 1 and fault == "channel":
        good = network.pack_header
        network.pack_header = lambda channel, *a, **k: good(channel + 1, *a, **k)
    if rank == 1 and fault == "hello":
        network.HELLO_MAGIC = 0x12345678
    theta = torch.nn.Parameter(torch.ones(4))
    opt = cd.DecentralizedOptimizer([theta], algorithm="dsgd", topology=cd.topology.ring(n), lr=0.1)
    for _ in range(2):
        opt.zero_grad()
        theta.sum().backward()
        opt.step()
    return opt.channel


@pytest.mark.parametrize("fault,expected", [
    ("foreign", r"rank 0, round 0: message from rank 1 is not a cocol_dist message \(magic 0xabababab\)"),
    ("channel", r"rank 0, round 0: expected a channel-(\d+) message from rank 1, got channel (\d+) from rank 1"),
    ("hello", r"rank 0, round 0: rank 1 did not send a cocol_dist hello \(protocol \d+, magic 0x12345678\): "
              r"another program or another cocol_dist version\?"),
])
def test_a_foreign_or_wrong_channel_message_is_named_not_misread(fault, expected):
    errors = run_group(_bad_sender, 2, fault, timeout=60, comm_timeout=5, expect_failure=True)
    name, msg = errors[0]
    assert name == "MessageMismatch", (name, msg)
    found = re.search(expected, msg)
    assert found, msg
    if fault == "channel":
        assert int(found.group(2)) == int(found.group(1)) + 1


def _two_optimizers_on_rank_1(rank, n):
    if rank == 1:  # builds one optimizer more than rank 0 first: its exchanges use the next channel
        cd.DecentralizedOptimizer([torch.nn.Parameter(torch.ones(2))], algorithm="dsgd",
                                  topology=cd.topology.ring(n), lr=0.1)
    _bad_sender(rank, n, None)


def test_ranks_on_different_channels_see_a_silent_neighbour():
    """Channels are part of the gloo tag, so a message on another channel never arrives: a rank that built
    its optimizers in another order waits, then names the neighbour and the hello it waited for."""
    t0 = time.monotonic()
    errors = run_group(_two_optimizers_on_rank_1, 2, timeout=60, comm_timeout=2, expect_failure=True)
    assert time.monotonic() - t0 < 30
    for rank, other in ((0, 1), (1, 0)):  # whoever gives up first closes its side: the other may see that
        name, msg = errors[rank]
        assert name == "NeighborTimeout", (name, msg)
        assert re.match(rf"rank {rank}, round 0: waiting for the hello of neighbour rank {other}: it (did not answer "
                        r"within 2 s|closed the connection)", msg), msg


# -- the optimizer and round planner's remaining argument checks ---------------------------------------

def test_local_steps_must_agree_across_param_groups():
    a, b = torch.nn.Parameter(torch.ones(2, 3)), torch.nn.Parameter(torch.ones(2, 1))
    with pytest.raises(ValueError, match=r"local_steps must be the same in every param group \(rounds are global\)"):
        cd.DecentralizedOptimizer([{"params": [a], "local_steps": 2}, {"params": [b], "local_steps": 3}],
                                  algorithm="cocol", topology=cd.topology.ring(2), network=cd.SimNetwork(2))


def test_custom_mixing_weights_of_the_wrong_shape_or_a_bad_row_are_refused():
    from cocol_dist.rounds import RoundPlanner
    ring = cd.topology.ring(4)

    def negative(g):
        return np.array([[1.2, -0.1, 0, -0.1], [-0.1, 1.2, -0.1, 0], [0, -0.1, 1.2, -0.1], [-0.1, 0, -0.1, 1.2]])

    with pytest.raises(cd.TopologyError, match=r"round 0: mixing weight row 0 must be non-negative and sum to 1, "
                                               r"sums to 1"):
        RoundPlanner(ring, 4, 0, weights=negative).plan(0)

    def halves(g):
        return np.full((4, 4), 0.5) * nx_adjacency_with_self(g)

    with pytest.raises(cd.TopologyError, match=r"round 0: mixing weight row 2 must be non-negative and sum to 1, "
                                               r"sums to 1.5"):
        RoundPlanner(ring, 4, 2, weights=halves).plan(0)
    with pytest.raises(cd.TopologyError, match=r"round 0: mixing matrix has shape \(3, 3\), expected \(4, 4\)"):
        RoundPlanner(ring, 4, 0, weights=lambda g: np.eye(3)).plan(0)


def nx_adjacency_with_self(graph):
    import networkx as nx
    return nx.to_numpy_array(graph, nodelist=range(graph.number_of_nodes())) + np.eye(graph.number_of_nodes())


def test_a_checkpoint_without_the_algorithms_state_is_named():
    theta = torch.nn.Parameter(torch.ones(2, 3))
    opt = cd.DecentralizedOptimizer([theta], algorithm="cocol", topology=cd.topology.ring(2), lr=0.1,
                                    network=cd.SimNetwork(2))
    theta.sum().backward()
    opt.step()
    state = opt.state_dict()
    algorithm_state = state["decentralized"]["algorithm_state"]
    assert "y" in algorithm_state
    del algorithm_state["y"]
    with pytest.raises(KeyError, match=r"cocol: checkpoint lacks algorithm state \['y'\]"):
        opt.load_state_dict(state)


def test_a_non_gloo_process_group_is_refused_naming_its_backend():
    """A real process group of another backend: torch's own 'fake' backend (this CPU build of torch has
    no NCCL), in a process of its own, as the group is process-wide."""
    code = ("import torch, torch.distributed as dist\n"
            "from torch.testing._internal.distributed.fake_pg import FakeStore\n"
            "dist.init_process_group('fake', store=FakeStore(), rank=0, world_size=2)\n"
            "import cocol_dist as cd\n"
            "try:\n"
            "    cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(3))], topology=cd.topology.ring(2))\n"
            "except cd.runtime.RuntimeNotInitialized as exc:\n"
            "    print('refused:', exc)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT)
    assert out.returncode == 0, out.stderr[-2000:]
    assert ("refused: cocol_dist exchanges messages over gloo; the process group uses 'fake': call "
            "cd.init(backend='gloo')") in out.stdout, out.stdout + out.stderr[-2000:]


def test_bad_waypoint_files_are_named(tmp_path):
    from cocol_dist.data import trajectories as tr
    square = np.array([[-0.5, -0.5], [0.5, -0.5], [0.5, 0.5], [-0.5, 0.5]])
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match=r"waypoint directory .*empty: no 1\.npy, 2\.npy, \.\.\. files"):
        tr.load_waypoints(tmp_path / "empty")
    bad = tmp_path / "bad"
    bad.mkdir()
    np.save(bad / "1.npy", np.where(np.eye(4, 2) > 0, np.nan, square))
    with pytest.raises(ValueError, match=r"waypoint file .*1\.npy: waypoints contain NaN or infinity"):
        tr.load_waypoints(bad)
    np.save(bad / "1.npy", np.array([["a", "b"]] * 4))
    with pytest.raises(ValueError, match=r"waypoint file .*1\.npy: waypoints must be numeric, got dtype <U1"):
        tr.load_waypoints(bad)
    np.save(bad / "1.npy", np.array([{"x": 1}] * 4, dtype=object))  # needs pickle: not a plain array
    with pytest.raises(ValueError, match=r"waypoint file .*1\.npy: not a numeric \.npy array \("):
        tr.load_waypoints(bad)


class _BrokenOnRank1(MNISTTask):
    def robot(self, cfg, rank, n):
        if rank == 1:
            raise RuntimeError("sensor driver crashed\nsecond line of detail")
        return super().robot(cfg, rank, n)


def _broken_robot(rank, n, argv):
    return runner.run(_BrokenOnRank1(), argv)


def test_an_unexpected_setup_exception_keeps_its_traceback_and_the_others_name_the_rank(mnist_dir, tmp_path):
    argv = ["--split", "iid", "--rounds", "2", "--no-progress", "--out", str(tmp_path / "r"), "--data-dir", mnist_dir]
    t0 = time.monotonic()
    errors = run_group(_broken_robot, 3, argv, timeout=120, comm_timeout=60, expect_failure=True)
    assert time.monotonic() - t0 < 45
    assert errors[1] == ("RuntimeError", "sensor driver crashed\nsecond line of detail")  # the original exception
    for r in (0, 2):
        assert errors[r] == ("UsageError", "rank 1 failed during setup: RuntimeError: sensor driver crashed")
