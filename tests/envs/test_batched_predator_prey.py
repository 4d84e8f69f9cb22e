"""cocol_dist.envs.batched_predator_prey: N tensor worlds against N mpe2 worlds, step by step."""

import numpy as np
import pytest
import torch

from cocol_dist.envs.batched_predator_prey import (
    NUM_AGENTS, BatchedPredatorPrey, record_batched_episode, spawn_positions,
)
from cocol_dist.envs.predator_prey import (
    ACT_DIM, LANDMARK_POSITIONS, NUM_PREDATORS, OBS_DIM, PredatorPrey, heuristic_prey_action, record_episode,
)

TOL = 1e-6
STEPS = 50  # the paper's episode: 200 AEC steps = 50 env cycles


def chase_actions(obs, rng, noise=0.6):
    """Predators pushed toward the prey (captures, crowding, landmark contacts) plus noise, some out of
    [0, 1] (the clipping).  obs (N, 3, 12): the prey's relative position is entries 8-9."""
    to_prey = obs[..., 8:10]
    act = np.zeros(obs.shape[:2] + (ACT_DIM,))
    act[..., 1], act[..., 2] = np.maximum(to_prey[..., 0], 0) * 4, np.maximum(-to_prey[..., 0], 0) * 4
    act[..., 3], act[..., 4] = np.maximum(to_prey[..., 1], 0) * 4, np.maximum(-to_prey[..., 1], 0) * 4
    return act + rng.normal(0.0, noise, act.shape)


def test_spawns_are_mpe2s_episode_spawns():
    seed, n = 7, 5
    batched = BatchedPredatorPrey(n, seed)
    batched.reset()  # episodes 0..4
    batched.reset()  # episodes 5..9
    ref = PredatorPrey(seed)
    for w in range(n):
        ref.reset(episode=n + w)
        np.testing.assert_array_equal(batched.world_state()[w].numpy(), ref.world_state())
    np.testing.assert_array_equal(spawn_positions(seed, [6])[0], batched.pos[1].numpy())
    assert batched.episode_index == 2 * n and batched.cycle == 0
    np.testing.assert_array_equal(batched.landmarks.numpy(), np.array(LANDMARK_POSITIONS))


@pytest.mark.parametrize("seed", [0, 3])
def test_a_full_episode_agrees_with_mpe2_from_the_same_state_with_the_same_actions(seed):
    """Two episodes of 50 cycles in 16 worlds; observations, rewards, captures and states within 1e-6."""
    n = 16
    rng = np.random.default_rng(seed)
    batched = BatchedPredatorPrey(n, seed)
    refs = [PredatorPrey(seed) for _ in range(n)]
    worst = {"obs": 0.0, "reward": 0.0, "state": 0.0}
    captures = contacts = 0
    for episode in range(2):
        obs = batched.reset().numpy()
        ref_obs = np.stack([r.reset(episode=episode * n + w) for w, r in enumerate(refs)])
        np.testing.assert_array_equal(obs, ref_obs)
        for t in range(STEPS):
            act = chase_actions(obs, rng)
            obs_t, rew_t, info = batched.step(act)
            out = [r.step(act[w]) for w, r in enumerate(refs)]
            obs = obs_t.numpy()
            ref_obs = np.stack([o[0] for o in out])
            state, ref_state = batched.world_state().numpy(), np.stack([r.world_state() for r in refs])
            worst["obs"] = max(worst["obs"], float(np.abs(obs - ref_obs).max()))
            worst["reward"] = max(worst["reward"], float(np.abs(rew_t.numpy() - [o[1] for o in out]).max()))
            worst["state"] = max(worst["state"], float(np.abs(state - ref_state).max()))
            np.testing.assert_array_equal(info["captures"].numpy(), [o[2]["captures"] for o in out])
            assert info["cycle"] == t + 1 and info["done"] == (t + 1 == STEPS) == out[0][2]["done"]
            captures += int(info["captures"].sum())
            gaps = np.linalg.norm(state[:, :, None, :2] - np.array(LANDMARK_POSITIONS)[None, None], axis=-1)
            contacts += int((gaps[:, :NUM_PREDATORS] < 0.2 + 0.075 + 0.01).sum())
    assert max(worst.values()) < TOL, worst
    # the run exercised what could break: captures (the +10 term and the contact force between
    # agents) and agents pressed against landmarks (the landmark contact force)
    assert captures > 20 and contacts > 20, (captures, contacts)


def test_heuristic_prey_matches_the_scalar_version_including_the_bounds():
    n = 400
    rng = np.random.default_rng(1)
    env = BatchedPredatorPrey(n, 0)
    pos = rng.uniform(-1.6, 1.6, (n, NUM_AGENTS, 2))
    pos[0, 0] = pos[0, 3]  # the prey on top of a predator: no direction to flee
    pos[1, 1] = pos[1, 3] - [0.5, 0.5]  # a tie between two nearest predators: the first wins
    pos[1, 2] = pos[1, 3] - [-0.5, 0.5]
    pos[1, 0] = pos[1, 3] + 5.0
    env.set_state(pos, np.zeros_like(pos))
    got = env.prey_actions().numpy()
    want = np.stack([heuristic_prey_action(p[3], p[:3]) for p in pos])
    np.testing.assert_array_equal(got, want)
    assert np.all(got[0] == 0.0) and (got[:, [1, 2, 3, 4]] == 0.0).any(axis=0).all()


def test_worlds_are_independent_and_copies_bit_identical():
    rng = np.random.default_rng(4)
    a, b = BatchedPredatorPrey(6, 11), BatchedPredatorPrey(6, 11)
    single = BatchedPredatorPrey(1, 11)
    a.reset(), b.reset()
    single.reset(episode=2)  # world 2 of a's first batch
    for _ in range(20):
        act = rng.normal(0.5, 0.7, (6, NUM_PREDATORS, ACT_DIM))
        oa, ra, _ = a.step(act)
        ob, rb, _ = b.step(act.copy())
        os_, rs, _ = single.step(act[2:3])
        assert a.state_digest() == b.state_digest() and torch.equal(oa, ob) and torch.equal(ra, rb)
        assert torch.equal(oa[2:3], os_) and torch.equal(ra[2:3], rs)
    other, fresh = BatchedPredatorPrey(6, 12), BatchedPredatorPrey(6, 11)
    other.reset(), fresh.reset()
    assert other.state_digest() != fresh.state_digest()


def test_observation_layout():
    env = BatchedPredatorPrey(3, 2)
    env.reset()
    obs, _, _ = env.step(np.random.default_rng(0).uniform(0, 1, (3, NUM_PREDATORS, ACT_DIM)))
    assert obs.shape == (3, NUM_PREDATORS, OBS_DIM) and obs.dtype == torch.float32
    s = env.world_state().numpy()
    pos, vel = s[..., :2], s[..., 2:]
    for w in range(3):
        for i in range(NUM_PREDATORS):
            others = [j for j in range(NUM_AGENTS) if j != i]
            expected = np.concatenate([vel[w, i], pos[w, i], *(pos[w, j] - pos[w, i] for j in others), vel[w, 3]])
            np.testing.assert_array_equal(obs[w, i].numpy(), expected.astype(np.float32))


def test_clear_errors():
    env = BatchedPredatorPrey(2, 0, episode_steps=1)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 3, 5)))
    env.reset()
    with pytest.raises(ValueError, match=r"shape \(2, 3, 5\)"):
        env.step(np.zeros((3, 5)))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((2, 3, 5), np.inf))
    assert env.step(np.zeros((2, 3, 5)))[2]["done"]
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros((2, 3, 5)))
    with pytest.raises(ValueError, match="n_envs"):
        BatchedPredatorPrey(0, 0)
    with pytest.raises(ValueError, match="shape"):
        env.set_state(np.zeros((2, 3, 2)), np.zeros((2, 3, 2)))


def test_rendering_a_batched_world_gives_mpe2s_frames(tmp_path):
    """World 1 of 3 is episode 1 of the run: its GIF equals mpe2's own recording of that episode."""
    import imageio.v2 as imageio

    def policy(obs):  # (..., 3, 12) -> (..., 3, 5): toward the prey
        return chase_actions(obs, np.random.default_rng(0), noise=0.0)

    frames = record_batched_episode(policy, str(tmp_path / "b.gif"), seed=2, world=1, n_envs=3, episode_steps=6)
    record_episode(lambda o: policy(o[None])[0], str(tmp_path / "m.gif"), seed=2, episode_steps=6, episode=1)
    got, want = imageio.mimread(str(tmp_path / "b.gif")), imageio.mimread(str(tmp_path / "m.gif"))
    # (pillow merges identical consecutive frames: the first cycle moves nobody, agents start at rest)
    assert frames == 7 and len(got) == len(want) >= 5
    assert all(np.array_equal(g, w) for g, w in zip(got, want))
    assert not np.array_equal(got[0], got[-1])
