"""The mapping example: model, streaming window, the moving disk graph, and short real runs."""
import json
import os

import networkx as nx
import numpy as np
import pytest
import torch

from cocol_dist import topology as topo
from cocol_dist.data import floorplan as fp, trajectories as tr
from cocol_dist.codec import aligned
from cocol_dist.network import HEADER_BYTES
from cocol_dist.errors import UsageError
from cocol_dist.runner import run
from cocol_dist.tasks.mapping import DiskSchedule, FourierNet, MappingTask, Positions, ScanStream, draw_maps
from harness import run_group

SMALL = ["--scans-per-robot", "240", "--window", "40", "--scans-per-round", "5", "--batch-size", "256",
         "--val-scans", "4", "--no-progress", "--threads", "1", "--scan-cache", "none"]


def test_fourier_net_is_the_papers():
    model = FourierNet()
    assert sum(p.numel() for p in model.parameters()) == 25601
    out = model(torch.randn(10, 2) * 500)
    assert out.shape == (10,) and bool(((out > 0) & (out < 1)).all())


def test_window_holds_the_latest_scans_and_moves_with_rounds():
    poses = np.stack([np.arange(50.0), np.zeros(50)], 1)
    scans = torch.zeros(50, 4, 3)
    scans[:, :, 2] = torch.arange(50.0)[:, None]  # the "label" column names the scan, to see where points come from
    stream = ScanStream(poses, scans, window=10, scans_per_round=3, batch_size=4000, seed=0)
    for k, latest in ((0, 9), (1, 12), (15, 54 % 50)):
        stream.move_to(k)
        assert stream.index == latest and stream.position()[0] == latest
        _, source = stream.next()
        expected = {(latest - j) % 50 for j in range(10)}  # the loop wraps around
        assert set(source.long().tolist()) == expected


def test_disk_schedule_follows_the_positions_and_counts_disconnected_rounds():
    far = np.stack([np.linspace(0, 100, 10), np.zeros(10)], 1)
    near = np.zeros((10, 2))
    positions = Positions([near, far], window=1, scans_per_round=1)
    schedule = DiskSchedule(positions, radius=25.0)
    assert schedule.time_varying
    for k in range(10):
        assert nx.utils.graphs_equal(schedule(k), topo.disk(positions(k), 25.0))
    connected = [nx.is_connected(schedule(k)) for k in range(10)]
    assert connected[:3] == [True, True, True] and not any(connected[3:])
    assert schedule.disconnected_before(10) == 7 and schedule.disconnected_before(3) == 0


def _robot(rank, n, argv):
    return run(MappingTask(), argv)


def test_seven_robots_map_together_over_gloo(tmp_path):
    out = tmp_path / "run"
    argv = ["--algorithm", "cocol", "--rounds", "6", "--eval-every", "3", "--out", str(out)] + SMALL
    run_group(_robot, 7, argv, timeout=240, comm_timeout=60)
    rows = [json.loads(line) for line in open(out / "log.jsonl")]
    assert [r["round"] for r in rows] == [0, 3, 6]
    for key in ("ssim_mean", "mse_mean", "val_loss_mean", "consensus_error", "graph_edges", "graph_connected",
                "disconnected_rounds", "bytes"):
        assert key in rows[-1], key
    assert len(rows[-1]["robots"]["ssim"]) == 7
    assert rows[-1]["val_loss_mean"] < rows[0]["val_loss_mean"]
    # bytes follow the moving graph: Σ over rounds of 2·edges messages of 2 vectors (θ̂, y) of 25,601 floats
    config = json.load(open(out / "config.json"))
    task = MappingTask()
    world = task.world({**config, "floorplan": str(out / "floorplan.png"), "trajectories": str(out / "trajectories")},
                       7)
    schedule = DiskSchedule(Positions(world.poses, 40, 5), world.radius)
    messages = sum(2 * schedule(k).number_of_edges() for k in range(6))
    per_stream = aligned(25601 * 4)  # float32 vectors, each padded to the codec's alignment
    assert rows[-1]["payload_bytes"] == messages * 2 * per_stream
    assert rows[-1]["bytes"] >= messages * (2 * per_stream + HEADER_BYTES)  # + the one-off hellos
    assert config["graph"]["time_varying"] and (out / "floorplan.png").exists()
    assert sorted(os.listdir(out / "trajectories")) == [f"{i}.npy" for i in range(1, 8)]
    assert sorted(os.listdir(out / "models")) == [f"robot{i}.pt" for i in range(7)]
    picture = draw_maps([str(out)], str(tmp_path / "maps.png"), robot=3)
    assert os.path.getsize(picture) > 0


def test_simulated_team_logs_disconnected_rounds_and_centralized_runs(tmp_path):
    run(MappingTask(), ["--backend", "sim", "--robots", "4", "--rounds", "4", "--eval-every", "2", "--scenario",
                        "high", "--comm-radius", "0.05", "--out", str(tmp_path / "sim")] + SMALL)
    last = json.loads(open(tmp_path / "sim" / "log.jsonl").read().splitlines()[-1])
    assert last["disconnected_rounds"] >= 1 and last["graph_connected"] is False
    run_group(_robot, 1, ["--algorithm", "centralized", "--rounds", "3", "--eval-every", "3",
                          "--out", str(tmp_path / "central")] + SMALL, timeout=120)
    rows = [json.loads(line) for line in open(tmp_path / "central" / "log.jsonl")]
    assert rows[-1]["bytes"] == 0 and rows[-1]["round"] == 3


def test_path_through_a_wall_is_refused_naming_the_robot(tmp_path):
    plan = fp.generate_floorplan(seed=0)
    fp.save_floorplan(plan, tmp_path / "plan.png")
    waypoints = tr.generate_trajectories(plan, robots=2, scenario="high", seed=0)
    bad = np.array([[-0.99, -0.99], [0.0, -0.99], [0.0, 0.0], [-0.99, -0.99]])  # the outer wall's corner
    tr.save_waypoints([waypoints[0], bad], tmp_path / "paths")
    with pytest.raises(UsageError, match="robot 1's path enters a wall.*2.npy"):
        run(MappingTask(), ["--backend", "sim", "--robots", "2", "--rounds", "1", "--floorplan",
                            str(tmp_path / "plan.png"), "--trajectories", str(tmp_path / "paths"),
                            "--out", str(tmp_path / "run")] + SMALL)


def _robot_with_own_radius(rank, n, argv):
    # at round 0: radius 0.556 links all four robots, 0.4 only 0-1, 0-2 and 2-3
    return run(MappingTask(), argv + ["--comm-radius", "0.556" if rank == 0 else "0.4"])


def test_ranks_that_build_different_graphs_are_stopped(tmp_path):
    argv = ["--rounds", "2", "--eval-every", "2", "--timeout", "10", "--out", str(tmp_path / "run")] + SMALL
    errors = run_group(_robot_with_own_radius, 4, argv, timeout=120, comm_timeout=10, expect_failure=True)
    assert any("disagree on the graph of round 0" in msg for _, msg in errors.values()), errors


def test_a_resumed_run_repeats_the_uninterrupted_one(tmp_path):
    argv = ["--backend", "sim", "--robots", "3", "--rounds", "6", "--eval-every", "2"] + SMALL
    run(MappingTask(), argv + ["--out", str(tmp_path / "a")])
    run(MappingTask(), argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "3"])
    run(MappingTask(), argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "3", "--resume"])
    keys = ("round", "ssim_mean", "val_loss_mean", "bytes", "disconnected_rounds", "consensus_error")
    rows = [[{k: json.loads(line)[k] for k in keys} for line in open(tmp_path / d / "log.jsonl")] for d in "ab"]
    assert rows[0] == rows[1] and len(rows[0]) == 4


def test_scan_cache_returns_what_the_lidar_computes(tmp_path):
    from cocol_dist.data.lidar import Lidar2D
    from cocol_dist.tasks.mapping import cached_scans
    plan = fp.generate_floorplan(seed=1)
    poses = tr.interpolate(fp.normalized_to_world(tr.generate_trajectories(plan, robots=1, scenario="high")[0],
                                                  plan.shape))[:60]
    lidar = Lidar2D(plan)
    cache = tmp_path / "scans"
    first = cached_scans(lidar, poses, "plan-a", str(cache))
    assert len(list(cache.iterdir())) == 1
    computed = torch.tensor(lidar.scan(poses), dtype=torch.float32)
    assert torch.equal(first, computed)
    (cached,) = cache.iterdir()
    stamp = cached.stat().st_mtime_ns
    again = cached_scans(lidar, poses, "plan-a", str(cache))  # read back, not recomputed
    assert torch.equal(again, computed) and cached.stat().st_mtime_ns == stamp
    # another plan, other poses or other lidar settings get their own file
    cached_scans(lidar, poses, "plan-b", str(cache))
    cached_scans(lidar, poses[:-1], "plan-a", str(cache))
    cached_scans(Lidar2D(plan, beams=10), poses, "plan-a", str(cache))
    assert len(list(cache.iterdir())) == 4
    cached.write_bytes(b"truncated")  # a damaged file is recomputed
    assert torch.equal(cached_scans(lidar, poses, "plan-a", str(cache)), computed)
    assert torch.equal(cached_scans(lidar, poses, "plan-a", None), computed)  # no cache


def test_batched_evaluation_matches_each_robot_alone():
    from cocol_dist.team import StackedModel
    from cocol_dist.tasks.mapping import evaluate_models
    task = MappingTask()
    cfg = vars(__import__("cocol_dist.runner", fromlist=["build_parser"]).build_parser(task).parse_args(SMALL))
    world = task.world({**cfg, "algorithm": "cocol"}, 3)
    torch.manual_seed(0)
    template = task._model(world)
    for vectorize in (False, True):
        team = StackedModel(template, 3, vectorize=vectorize)
        with torch.no_grad():
            for p in team.parameters():
                p.add_(0.05 * torch.randn_like(p))  # three different models
        rows = evaluate_models(lambda xy: team(xy, shared_input=True), world)
        for i, row in enumerate(rows):
            single = task._model(world)
            single.load_state_dict(team.robot_state_dict(i))
            alone = task._evaluate(single, world)
            for key in ("ssim", "mse", "val_loss"):
                assert row[key] == pytest.approx(alone[key], rel=1e-4, abs=1e-6), (vectorize, i, key)


def test_floorplan_border_and_device_checks(tmp_path):
    occupancy = np.zeros((120, 200))
    occupancy[:, 100] = 1.0
    occupancy[50:70, 100] = 0.0  # a door
    fp.save_floorplan(occupancy, tmp_path / "plan.png")
    task = MappingTask()
    from cocol_dist.runner import build_parser
    cfg = vars(build_parser(task).parse_args(SMALL + ["--floorplan", str(tmp_path / "plan.png"), "--robots", "2"]))
    world = task.world({**cfg, "algorithm": "cocol"}, 2)
    border = round(30 * 200 / 2167)  # the paper's 30 px of 2167, scaled
    assert world.occupancy[:border].all() and world.occupancy[:, -border:].all()
    assert not world.occupancy[border:-border, border:100].any()
    world = task.world({**cfg, "algorithm": "cocol", "border": 5}, 2)
    assert world.occupancy[:5].all() and not world.occupancy[5, 5:100].any()
    with pytest.raises(UsageError, match="needs --backend sim"):
        MappingTask._device({**cfg, "algorithm": "cocol", "backend": "gloo", "device": "cuda"})
    if not torch.cuda.is_available():
        with pytest.raises(UsageError, match="no CUDA device"):
            MappingTask._device({**cfg, "algorithm": "cocol", "backend": "sim", "device": "cuda"})


def test_schedule_rounds_make_a_run_the_prefix_of_a_longer_one():
    from cocol_dist.runner import build_parser, log_decay
    task = MappingTask()
    args = build_parser(task).parse_args(["--rounds", "30", "--schedule-rounds", "4000", "--algorithm", "dinno"])
    task.configure(args)
    full, prefix = log_decay(1e-3, 1e-4, 4000), log_decay(1e-3, args.lr_final, 30)
    for k in range(30):
        assert prefix(k) == pytest.approx(full(k), rel=1e-12)
    assert args.lr_final == pytest.approx(1e-3 * 0.1 ** (29 / 3999))
    args = build_parser(task).parse_args(["--rounds", "30", "--schedule-rounds", "4000", "--algorithm", "dsgt"])
    task.configure(args)
    assert args.lr_final is None  # DSGT's step is constant: nothing to cut
    with pytest.raises(UsageError, match="shorter than --rounds"):
        task.configure(build_parser(task).parse_args(["--rounds", "30", "--schedule-rounds", "20"]))
