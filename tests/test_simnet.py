"""The simulated network runs the same algorithm code with the same byte accounting as gloo: both
backends must walk the same trajectories (deterministic gradients, float64) and count the same bytes."""
import json

import pytest
import torch

import cocol_dist as cd
from cocol_dist.quadratic import LeastSquares
from cocol_dist.runner import run
from cocol_dist.tasks.mnist import MNISTConvNet, MNISTTask
from harness import run_group
from synthetic import write_mnist_test_set
from workers import least_squares_run, make_topology

N, ROUNDS = 5, 8
CASES = {
    "cocol": {"local_steps": 2, "mu": 0.3},                 # Adam inner, reset every round
    "dinno": {"inner": "sgd", "local_steps": 2},
    "dsgt": {},
    "kgt": {"local_steps": 3},
    "dsgd": {"local_steps": 2},
    "allreduce": {},
}


def simulate(alg, opts, kind):
    problem = LeastSquares.random(N)
    theta = torch.nn.Parameter(torch.zeros(N, problem.dim, dtype=torch.float64))
    opt = cd.DecentralizedOptimizer([theta], algorithm=alg, topology=make_topology(kind, N), lr=0.1,
                                    network=cd.SimNetwork(N), **opts)
    snapshots = []
    while opt.round < ROUNDS:
        opt.zero_grad()
        sum(problem.loss(i, theta[i]) for i in range(N)).backward()
        opt.step()
        if opt.round_completed:
            snapshots.append(theta.detach().clone())
    return torch.stack(snapshots), opt


def _gloo(rank, n, kind):
    return {alg: least_squares_run(rank, n, {"algorithm": alg, "lr": 0.1, "rounds": ROUNDS, "options": opts,
                                             "topology": kind}) for alg, opts in CASES.items()}


@pytest.mark.parametrize("kind", ["ring", "random-varying"])
def test_sim_and_gloo_backends_give_the_same_trajectories_and_bytes(kind):
    gloo = run_group(_gloo, N, kind, timeout=120)
    for alg, opts in CASES.items():
        sim, opt = simulate(alg, opts, kind)
        real = torch.stack([torch.stack(r[alg]["snapshots"]) for r in gloo], dim=1)  # (round, robot, d)
        assert torch.allclose(sim, real, atol=1e-11, rtol=1e-9), (alg, (sim - real).abs().max())
        per_robot = [c.summary()["bytes_sent"] for c in opt.counter.robots]
        assert per_robot == [r[alg]["stats"]["bytes_sent"] for r in gloo], alg
        assert opt.stats()["bytes_sent"] == sum(per_robot)
        assert opt.stats()["bytes_sent_last_round"] == sum(r[alg]["stats"]["bytes_sent_last_round"] for r in gloo)


def test_stacked_model_vectorized_equals_loop_and_single_models():
    torch.manual_seed(0)
    template = MNISTConvNet()
    fast, slow = cd.StackedModel(template, 3, vectorize=True), cd.StackedModel(template, 3)
    x = torch.randn(3, 5, 1, 28, 28)
    assert torch.allclose(fast(x), slow(x), atol=1e-5)
    assert torch.allclose(fast(x)[1], template(x[1]), atol=1e-5)
    assert fast.robot_state_dict(2).keys() == template.state_dict().keys()
    assert sum(p.numel() for p in fast.parameters()) == 3 * 28440


def test_sim_requires_stacked_parameters():
    with pytest.raises(ValueError, match="stacked along dim 0"):
        cd.DecentralizedOptimizer(MNISTConvNet().parameters(), topology=cd.topology.ring(4),
                                  network=cd.SimNetwork(4))


def _mnist(rank, n, argv):
    return run(MNISTTask(), argv)


@pytest.fixture()
def mnist_dir(tmp_path):
    return write_mnist_test_set(tmp_path, per_class=60, seed=1)


def test_mnist_sim_backend_logs_like_the_gloo_backend(mnist_dir, tmp_path):
    common = ["--rounds", "4", "--eval-every", "2", "--data-dir", mnist_dir, "--no-progress", "--split",
              "two-classes", "--algorithm", "kgt", "--local-steps", "2"]
    run_group(_mnist, 4, common + ["--out", str(tmp_path / "gloo")], timeout=120)
    run(MNISTTask(), common + ["--out", str(tmp_path / "sim"), "--backend", "sim", "--robots", "4"])
    rows = {b: [json.loads(line) for line in open(tmp_path / b / "log.jsonl")] for b in ("gloo", "sim")}
    assert [r["round"] for r in rows["sim"]] == [r["round"] for r in rows["gloo"]] == [0, 2, 4]
    for g, s in zip(rows["gloo"], rows["sim"]):
        assert s["bytes"] == g["bytes"] and s["monitor_bytes"] == g["monitor_bytes"]
        assert s["gradient_evaluations"] == g["gradient_evaluations"]
        assert s["loss_mean"] == pytest.approx(g["loss_mean"], rel=1e-4)
        assert s["consensus_error"] == pytest.approx(g["consensus_error"], rel=1e-3, abs=1e-6)
    assert len(list((tmp_path / "sim" / "models").iterdir())) == 4


def test_stop_at_ends_the_run_at_the_first_evaluation_reaching_the_target(mnist_dir, tmp_path):
    argv = ["--rounds", "40", "--eval-every", "2", "--data-dir", mnist_dir, "--no-progress", "--split", "iid",
            "--backend", "sim", "--robots", "3", "--stop-at", "0.0", "--out", str(tmp_path / "s")]
    run(MNISTTask(), argv)
    rows = [json.loads(line) for line in open(tmp_path / "s" / "log.jsonl")]
    assert [r["round"] for r in rows] == [0]  # any accuracy ≥ 0: stops at once, every robot agrees
    run_group(_mnist, 3, [a if a != str(tmp_path / "s") else str(tmp_path / "g") for a in argv
                          if a not in ("--backend", "sim", "--robots", "3")], timeout=120)
    rows = [json.loads(line) for line in open(tmp_path / "g" / "log.jsonl")]
    assert [r["round"] for r in rows] == [0] and "communication_seconds" in rows[0]


@pytest.mark.parametrize("argv,text", [
    (["--backend", "sim"], "--backend sim needs --robots N"),
    (["--backend", "sim", "--robots", "3", "--algorithm", "centralized"], "takes no --backend sim"),
    (["--robots", "5"], "--robots 5 but torchrun started 1 processes"),
])
def test_backend_flags_are_checked(mnist_dir, tmp_path, argv, text):
    errors = run_group(_mnist, 1, ["--rounds", "1", "--data-dir", mnist_dir, "--out", str(tmp_path / "x")] + argv,
                       timeout=60, expect_failure=True)
    assert errors[0][0] == "UsageError" and text in errors[0][1]


def test_stacked_model_and_sim_network_check_their_arguments():
    with pytest.raises(ValueError, match="robots must be >= 1"):
        cd.StackedModel(MNISTConvNet(), 0)
    with pytest.raises(ValueError, match="without buffers"):
        cd.StackedModel(torch.nn.BatchNorm1d(3), 2)
    with pytest.raises(ValueError, match="at least one robot"):
        cd.SimNetwork(0)


def test_both_backends_describe_the_team_by_rank_world_size_and_stacked_only():
    net = cd.SimNetwork(3)
    assert (net.rank, net.world_size, net.stacked) == (0, 3, True)
    assert cd.ProcessGroupNetwork.stacked is False
    # `local_robots` duplicated world_size (sim) or 1 (gloo) and was never read
    assert not hasattr(net, "local_robots") and not hasattr(cd.ProcessGroupNetwork, "local_robots")


def test_a_simulated_teams_checkpoint_does_not_load_into_one_gloo_robot():
    def worker(rank, n):
        team = cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(n, 3))], topology=cd.topology.ring(n),
                                         network=cd.SimNetwork(n))
        robot = cd.DecentralizedOptimizer([torch.nn.Parameter(torch.zeros(3))], topology=cd.topology.ring(n))
        try:
            robot.load_state_dict(team.state_dict())
        except ValueError as exc:
            return str(exc)
    msg = run_group(worker, 1)[0]
    assert msg is not None and "saved with stacked=True" in msg
