"""The predator-prey example: one shared world over real gloo ranks, and a short training run."""
import json
import os

import numpy as np
import pytest
import torch

from cocol_dist.envs.batched_predator_prey import BatchedPredatorPrey
from cocol_dist.envs.predator_prey import PredatorPrey
from cocol_dist.network import HEADER_BYTES
from cocol_dist.optimizer import default_network
from cocol_dist.rl import ppo
from cocol_dist.errors import UsageError
from cocol_dist.runner import run
from cocol_dist.tasks.marl import MARLTask, SharedWorld, rounds_per_iteration, watch
from harness import run_group


def _shared_world(rank, n, other_seed_on_rank2, sync="policies", envs=0):
    seed = 5 if (other_seed_on_rank2 and rank == 2) else 0
    env = BatchedPredatorPrey(envs, seed=seed) if envs else PredatorPrey(seed=seed)
    torch.manual_seed(100 + rank)  # every robot its own policy
    world = SharedWorld(env, ppo.Actor(), rank, n, seed=0, network=default_network(), sync=sync)
    digests = []
    for _ in range(3):
        rollout = world.collect(episodes=2)
        digests.append(env.state_digest())
    return digests, rollout.actions, world.environment_bytes()


@pytest.mark.parametrize("sync", ["policies", "actions"])
def test_world_copies_stay_identical_while_robots_act_on_their_own_policies(sync):
    results = run_group(_shared_world, 3, False, sync, timeout=120)
    digests, actions, env_bytes = zip(*results)
    assert digests[0] == digests[1] == digests[2] and len(set(digests[0])) == 3  # 300 cycles, same world
    assert np.array_equal(actions[0], actions[1]) and np.array_equal(actions[1], actions[2])
    # each robot's column differs from the others: three policies really act
    assert not np.allclose(actions[0][:, :, 0], actions[0][:, :, 1])
    if sync == "actions":  # 300 cycles; per cycle 2 messages of 5 actions + 1 checksum (float32) + header
        assert env_bytes[0] == 3 * 300 * 2 * (6 * 4 + HEADER_BYTES)
    else:  # 3 rollouts; per rollout 2 messages of the actor's 9,477 parameters + 1 checksum + header
        assert env_bytes[0] == 3 * 3 * 2 * (9478 * 4 + HEADER_BYTES)


def test_both_ways_of_sharing_the_world_give_the_same_rollouts():
    policies = run_group(_shared_world, 3, False, "policies", timeout=120)
    actions = run_group(_shared_world, 3, False, "actions", timeout=120)
    assert policies[0][0] == actions[0][0] and np.array_equal(policies[0][1], actions[0][1])


@pytest.mark.parametrize("sync", ["policies", "actions"])
def test_batched_world_copies_stay_identical_and_both_syncs_agree(sync):
    """--envs 2: every process steps two tensor worlds; 3 rollouts of 2 episodes, the same on every rank."""
    results = run_group(_shared_world, 3, False, sync, 2, timeout=120)
    digests, actions, env_bytes = zip(*results)
    assert digests[0] == digests[1] == digests[2] and len(set(digests[0])) == 3
    assert actions[0].shape == (2, 50, 3, 5) and np.array_equal(actions[0], actions[2])
    assert not np.allclose(actions[0][:, :, 0], actions[0][:, :, 1])
    if sync == "actions":  # 150 steps of 2 worlds; per step 2 messages of 2 x 5 actions + 1 checksum + header
        per_message = env_bytes[0] / (3 * 150 * 2) - HEADER_BYTES  # (the codec may pad 44 bytes to 8-byte words)
        assert per_message in (11 * 4, 12 * 4), per_message
    else:
        assert env_bytes[0] == 3 * 3 * 2 * (9478 * 4 + HEADER_BYTES)
    if sync == "policies":  # the other mode gives the same rollouts
        other = run_group(_shared_world, 3, False, "actions", 2, timeout=120)
        assert other[0][0] == digests[0] and np.array_equal(other[0][1], actions[0])


def test_a_diverging_batched_world_stops_the_run_naming_the_robot():
    errors = run_group(_shared_world, 3, True, "policies", 2, timeout=120, expect_failure=True)
    assert any("robot 2's copy of the world differs" in msg for _, msg in errors.values()), errors


@pytest.mark.parametrize("sync", ["policies", "actions"])
def test_a_diverging_world_copy_stops_the_run_naming_the_robot(sync):
    errors = run_group(_shared_world, 3, True, sync, timeout=120, expect_failure=True)
    assert any("robot 2's copy of the world differs" in msg for _, msg in errors.values()), errors
    assert all(name in ("CommunicationError", "NeighborTimeout") for name, _ in errors.values())


def test_rounds_per_iteration_follow_the_algorithm():
    assert rounds_per_iteration("cocol", 5) == 1 and rounds_per_iteration("kgt", 5) == 1
    assert rounds_per_iteration("dsgt", 5) == 5 and rounds_per_iteration("centralized", 10) == 1


def _robot(rank, n, argv):
    return run(MARLTask(), argv)


def _cocol_over_gloo(out, iterations, timeout):
    """Three predators with CoCoL over gloo, 14 batched worlds; the log rows, after checking their counts and
    the learning traffic (one round per rollout: each robot sends θ̂ and y, actor + critic, to 2 neighbours)."""
    argv = ["--algorithm", "cocol", "--iterations", str(iterations), "--lr", "1e-3", "--envs", "14", "--out", str(out),
            "--no-progress"]
    run_group(_robot, 3, argv, timeout=timeout, comm_timeout=60)
    rows = [json.loads(line) for line in open(out / "log.jsonl")]
    assert len(rows) == iterations + 1 and rows[-1]["env_steps"] == (iterations + 1) * 14 * 50
    d = 9477 + 9217
    assert rows[-1]["bytes"] == iterations * 3 * 2 * (2 * d * 4 + HEADER_BYTES)
    return rows


def test_three_predators_run_cocol_log_its_traffic_and_the_run_can_be_watched(tmp_path):
    """A short run: the log's counts and bytes, the config, and --watch rendering its policies."""
    out = tmp_path / "run"
    rows = _cocol_over_gloo(out, iterations=3, timeout=240)
    assert rows[-1]["environment_bytes"] > 0 and rows[-1]["paper_timesteps"] == 4 * rows[-1]["env_steps"]
    config = json.load(open(out / "config.json"))
    assert config["optimizer"]["local_steps"] == 5 and config["data"]["rounds_per_iteration"] == 1
    assert config["envs"] == 14 and config["data"]["envs"] == 14
    video = run(MARLTask(), ["--watch", str(out), "--video", str(tmp_path / "episode.gif"), "--episode-steps", "5",
                             "--envs", "14"])
    assert video == str(tmp_path / "episode.gif") and os.path.getsize(video) > 0
    assert os.path.getsize(watch(str(out), str(tmp_path / "world3.gif"), episode_steps=5, envs=14, world=3)) > 0


@pytest.mark.slow
def test_three_predators_learn_with_cocol(tmp_path):
    """A longer run (seeded, so deterministic) whose reward ends above the random policy's (minutes)."""
    rewards = [r["reward_mean"] for r in _cocol_over_gloo(tmp_path / "run", iterations=50, timeout=400)]
    assert np.mean(rewards[-10:]) > np.mean(rewards[:10]) + 3.0, rewards


def test_the_simulated_team_repeats_the_gloo_run(tmp_path):
    """--backend sim: three predators in one process; same rollouts, rewards and learning bytes as 3 gloo ranks."""
    argv = ["--algorithm", "cocol", "--iterations", "3", "--envs", "7", "--no-progress"]
    run_group(_robot, 3, argv + ["--out", str(tmp_path / "g")], timeout=120)
    run(MARLTask(), argv + ["--out", str(tmp_path / "s"), "--backend", "sim", "--threads", "1"])
    keys = ("round", "bytes", "env_steps", "gradient_evaluations")
    rows = [[json.loads(line) for line in open(tmp_path / d / "log.jsonl")] for d in "gs"]
    assert [[r[k] for k in keys] for r in rows[0]] == [[r[k] for k in keys] for r in rows[1]]
    np.testing.assert_allclose([r["reward_mean"] for r in rows[0]], [r["reward_mean"] for r in rows[1]], atol=1e-4)
    assert rows[1][-1]["bytes"] > 0 and rows[1][-1]["environment_bytes"] == 0
    for i in range(3):  # the final models agree too (the same algorithm code, batched over the team)
        g = torch.load(tmp_path / "g" / "models" / f"robot{i}.pt")
        s = torch.load(tmp_path / "s" / "models" / f"robot{i}.pt")
        for k in g:
            torch.testing.assert_close(g[k], s[k], atol=1e-5, rtol=1e-4)


def test_centralized_and_dsgt_count_rounds_per_rollout(tmp_path):
    run_group(_robot, 1, ["--algorithm", "centralized", "--iterations", "2", "--episodes", "2", "--out",
                          str(tmp_path / "c"), "--no-progress"], timeout=120)
    rows = [json.loads(line) for line in open(tmp_path / "c" / "log.jsonl")]
    assert [r["round"] for r in rows] == [0, 1, 2] and rows[-1]["bytes"] == 0 and rows[-1]["steps"] == 20
    run_group(_robot, 3, ["--algorithm", "dsgt", "--iterations", "2", "--episodes", "2", "--out",
                          str(tmp_path / "d"), "--no-progress"], timeout=120)
    rows = [json.loads(line) for line in open(tmp_path / "d" / "log.jsonl")]
    assert [r["round"] for r in rows] == [0, 5, 10] and rows[-1]["env_steps"] == 3 * 2 * 50


@pytest.mark.parametrize("argv, message", [
    (["--rounds", "10"], "counts --iterations"),
    (["--backend", "sim", "--robots", "2"], "--backend sim needs --robots 3"),
    (["--backend", "sim", "--sim-batching", "vmap"], "--sim-batching loop"),
    (["--envs", "4"], "must be a multiple of --envs"),
    (["--algorithm", "cocol", "--epochs", "3"], "--epochs does not apply"),
    (["--iterations", "0"], "--iterations, --episodes, --episode-steps, --epochs and --log-every must be >= 1"),
])
def test_flags_the_example_refuses(argv, message):
    with pytest.raises(UsageError, match=message):
        run(MARLTask(), argv + ["--no-progress"])


@pytest.mark.parametrize("extra", [[], ["--envs", "2"]], ids=["mpe2", "batched"])
def test_a_resumed_run_repeats_the_uninterrupted_one(tmp_path, extra):
    """Checkpoint at round 2, resume from it: the log is that of the run that never stopped."""
    argv = ["--iterations", "4", "--episodes", "2", "--no-progress"] + extra
    run_group(_robot, 3, argv + ["--out", str(tmp_path / "a")], timeout=120)
    run_group(_robot, 3, argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "2"], timeout=120)
    run_group(_robot, 3, argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "2", "--resume"], timeout=120)
    keys = ("round", "reward_mean", "bytes", "environment_bytes", "env_steps", "consensus_error")
    rows = [[{k: json.loads(line)[k] for k in keys} for line in open(tmp_path / d / "log.jsonl")] for d in "ab"]
    assert rows[0] == rows[1] and len(rows[0]) == 5


def test_a_resumed_simulated_team_repeats_the_uninterrupted_one(tmp_path):
    argv = ["--iterations", "4", "--episodes", "2", "--envs", "2", "--backend", "sim", "--threads", "1",
            "--no-progress"]
    run(MARLTask(), argv + ["--out", str(tmp_path / "a")])
    run(MARLTask(), argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "2"])
    run(MARLTask(), argv + ["--out", str(tmp_path / "b"), "--checkpoint-every", "2", "--resume"])
    keys = ("round", "reward_mean", "bytes", "env_steps", "consensus_error")
    rows = [[{k: json.loads(line)[k] for k in keys} for line in open(tmp_path / d / "log.jsonl")] for d in "ab"]
    assert rows[0] == rows[1] and len(rows[0]) == 5


def test_a_team_of_other_than_three_predators_is_refused():
    errors = run_group(_robot, 2, ["--iterations", "1", "--no-progress"], timeout=60, expect_failure=True)
    assert all(name == "UsageError" and "predator-prey has 3 predators" in msg for name, msg in errors.values())


def test_watching_a_run_without_models_names_the_directory(tmp_path):
    with pytest.raises(UsageError, match="models holds no robot<i>.pt"):
        run(MARLTask(), ["--watch", str(tmp_path), "--video", str(tmp_path / "x.gif")])
