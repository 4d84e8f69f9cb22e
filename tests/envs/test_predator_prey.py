"""cocol_dist.envs.predator_prey: the paper's simple_tag variant on the real mpe2 simulator."""

import numpy as np
import pytest

from cocol_dist.envs import predator_prey as pp
from cocol_dist.envs.predator_prey import (
    ACT_DIM, LANDMARK_POSITIONS, MINUS_X, MINUS_Y, NUM_PREDATORS, OBS_DIM, PLUS_X, PLUS_Y,
    PredatorPrey, heuristic_prey_action, record_episode,
)

STILL = np.zeros((NUM_PREDATORS, ACT_DIM))


def place(env, predators, prey):
    """Put the agents at given positions, at rest (the test's own spawn)."""
    for agent, pos in zip(env.world.agents, list(predators) + [prey]):
        agent.state.p_pos = np.array(pos, dtype=np.float64)
        agent.state.p_vel = np.zeros(2)


@pytest.fixture
def env():
    e = PredatorPrey(seed=0)
    e.reset()
    yield e
    e.close()


# ---- heuristic prey ----------------------------------------------------------------------------

def test_heuristic_prey_flees_nearest_predator_with_unit_max_component():
    far, near = (-1.0, -1.0), (0.2, 0.4)  # nearest sits below-left of the prey at (0.5, 0.5)
    a = heuristic_prey_action((0.5, 0.5), [far, near, (2.0, 2.0)])
    away = np.array([0.3, 0.1]) / 0.3
    assert a[PLUS_X] == pytest.approx(away[0]) and a[PLUS_Y] == pytest.approx(away[1])
    assert a[MINUS_X] == 0.0 and a[MINUS_Y] == 0.0 and a[0] == 0.0
    assert a.shape == (ACT_DIM,) and a.min() >= 0.0 and a.max() == pytest.approx(1.0)


@pytest.mark.parametrize("prey, predator, zeroed, kept", [
    ((1.25, 0.5), (1.0, 0.3), PLUS_X, PLUS_Y),      # beyond +x: no further +x push
    ((-1.3, 0.2), (-1.0, 0.0), MINUS_X, PLUS_Y),    # beyond -x
    ((0.3, 1.2), (0.0, 1.0), PLUS_Y, PLUS_X),       # exactly at +y bound
    ((0.2, -1.5), (0.0, -1.0), MINUS_Y, PLUS_X),    # beyond -y
])
def test_heuristic_prey_zeroes_the_outward_slot_beyond_the_bound(prey, predator, zeroed, kept):
    a = heuristic_prey_action(prey, [predator])
    assert a[zeroed] == 0.0 and a[kept] > 0.0


def test_heuristic_prey_inside_the_bound_pushes_outward():
    assert heuristic_prey_action((1.1, 0.0), [(0.9, 0.0)])[PLUS_X] == 1.0


def test_heuristic_prey_on_top_of_a_predator_does_nothing():
    assert np.all(heuristic_prey_action((0.1, 0.1), [(0.1, 0.1)]) == 0.0)


def test_prey_runs_away_in_the_simulator(env):
    # Unobstructed lane: the prey at (0.5, -0.4) flees +x from the predator at (0.2, -0.4).
    place(env, [(0.2, -0.4), (-0.8, -0.8), (-0.5, 0.9)], (0.5, -0.4))
    dists = []
    for _ in range(5):
        env.step(STILL)
        dists.append(np.linalg.norm(env.prey_position() - env.predator_positions()[0]))
    assert np.all(np.diff(dists) > 0) and dists[-1] > 0.6  # started 0.3 apart
    assert env.world_state()[3, 2] > 0.0  # prey velocity +x


def test_prey_respects_the_bound_in_the_simulator(env):
    place(env, [(1.0, 0.3), (-0.8, -0.8), (-0.5, 0.9)], (1.25, 0.5))
    for _ in range(3):
        env.step(STILL)
    vx, vy = env.world_state()[3, 2:]
    # The +x slot is zeroed: only the +y flight remains (mpe2's soft contacts leave ~1e-80 noise).
    assert abs(vx) < 1e-12 and vy > 0.5


# ---- world setup, observations, rewards, actions -----------------------------------------------

def test_landmarks_agents_and_physics_match_the_paper(env):
    for episode in range(3):
        env.reset()
        landmarks = env.world.landmarks
        assert np.array_equal([lm.state.p_pos for lm in landmarks], np.array(LANDMARK_POSITIONS))
        assert all(lm.size == 0.2 and lm.collide and not lm.movable for lm in landmarks)
        state = env.world_state()
        assert np.all(np.abs(state[:, :2]) <= 1.0) and np.all(state[:, 2:] == 0.0)
    preds, prey = env.world.agents[:NUM_PREDATORS], env.world.agents[NUM_PREDATORS]
    assert all(a.adversary and (a.size, a.accel, a.max_speed) == (0.075, 3.0, 1.0) for a in preds)
    assert not prey.adversary and (prey.size, prey.accel, prey.max_speed) == (0.05, 4.0, 1.3)
    w = env.world
    assert (w.dt, w.damping, w.contact_force, w.contact_margin) == (0.1, 0.25, 100.0, 1e-3)


def test_observation_layout_has_no_landmarks(env):
    rng = np.random.default_rng(0)
    for _ in range(5):
        obs, _, _ = env.step(rng.uniform(0, 1, (NUM_PREDATORS, ACT_DIM)))
    assert obs.shape == (NUM_PREDATORS, OBS_DIM) and obs.dtype == np.float32
    state = env.world_state()
    pos, vel = state[:, :2], state[:, 2:]
    for i in range(NUM_PREDATORS):
        others = [j for j in range(NUM_PREDATORS + 1) if j != i]
        expected = np.concatenate([vel[i], pos[i], *(pos[j] - pos[i] for j in others), vel[3]])
        np.testing.assert_array_equal(obs[i], expected.astype(np.float32))
    assert np.any(vel[:NUM_PREDATORS] != 0.0)  # the velocity entries were really exercised


def test_shared_reward_matches_positions_including_a_capture(env):
    # Predator 0 overlaps the prey (0.1 < 0.075 + 0.05): one capture this cycle.
    place(env, [(0.5, -0.4), (-0.8, -0.8), (-0.5, 0.9)], (0.6, -0.4))
    for step in range(4):
        _, reward, info = env.step(STILL)
        state = env.world_state()
        dists = np.linalg.norm(state[:NUM_PREDATORS, :2] - state[3, :2], axis=1)
        captures = int(np.sum(dists < 0.075 + 0.05))
        assert reward == pytest.approx(-0.1 * dists.sum() + 10.0 * captures, abs=1e-12)
        assert info["captures"] == captures
        assert len(set(info["predator_rewards"])) == 1 and info["predator_rewards"][0] == reward
        if step == 0:
            assert captures == 1


def test_actions_use_the_paper_slot_order_and_are_clipped(env):
    place(env, [(0.5, -0.4), (-0.8, -0.8), (-0.5, 0.9)], (0.0, -0.8))
    a = np.zeros((NUM_PREDATORS, ACT_DIM))
    a[0, PLUS_X], a[1, MINUS_X], a[2, PLUS_Y] = 1.0, 1.0, 1.0
    env.step(a)
    vel = env.world_state()[:NUM_PREDATORS, 2:]
    assert vel[0, 0] > 0 and vel[1, 0] < 0 and vel[2, 1] > 0
    # Out-of-range actions act exactly like their clipped values.
    twin = PredatorPrey(seed=5)
    ref = PredatorPrey(seed=5)
    twin.reset(), ref.reset()
    wild = np.array([[-3.0, 7.0, 0.5, -1.0, 2.0]] * NUM_PREDATORS)
    twin.step(wild)
    ref.step(np.clip(wild, 0.0, 1.0))
    assert twin.state_digest() == ref.state_digest()


def test_clear_errors(env):
    with pytest.raises(ValueError, match=r"shape \(3, 5\)"):
        env.step(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="finite"):
        env.step(np.full((3, 5), np.nan))
    fresh = PredatorPrey(seed=0, episode_steps=2)
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(STILL)
    fresh.reset()
    fresh.step(STILL)
    assert fresh.step(STILL)[2]["done"]
    with pytest.raises(RuntimeError, match="reset"):
        fresh.step(STILL)
    with pytest.raises(RuntimeError, match="rgb_array"):
        fresh.render_frame()


# ---- determinism -------------------------------------------------------------------------------

def test_identically_seeded_copies_stay_bit_identical():
    a, b = PredatorPrey(seed=11), PredatorPrey(seed=11)
    rng = np.random.default_rng(3)
    a.reset(), b.reset()
    steps = 0
    for _ in range(6 * pp.DEFAULT_EPISODE_STEPS):  # 300 cycles over 6 episodes
        act = rng.normal(0.5, 0.7, (NUM_PREDATORS, ACT_DIM))
        oa, ra, ia = a.step(act)
        ob, rb, _ = b.step(act.copy())
        assert a.state_digest() == b.state_digest() and ra == rb and np.array_equal(oa, ob)
        steps += 1
        if ia["done"]:
            np.testing.assert_array_equal(a.reset(), b.reset())
    assert steps == 300 and a.episode_index == 7


def test_each_episode_spawn_follows_from_seed_and_episode_index():
    run = PredatorPrey(seed=4)
    spawns = []
    for _ in range(3):
        run.reset()
        spawns.append(run.world_state())
    assert not np.array_equal(spawns[0], spawns[1])
    replay = PredatorPrey(seed=4)
    replay.reset(episode=2)
    np.testing.assert_array_equal(replay.world_state(), spawns[2])
    replay.reset(seed=4)  # a new seed restarts at episode 0
    np.testing.assert_array_equal(replay.world_state(), spawns[0])
    other = PredatorPrey(seed=5)
    other.reset()
    assert not np.array_equal(other.world_state(), spawns[0])


# ---- rendering ---------------------------------------------------------------------------------

def test_record_episode_writes_a_gif(tmp_path):
    path = tmp_path / "episode.gif"
    seen = []

    def policy(obs):
        seen.append(obs.shape)
        return np.full((NUM_PREDATORS, ACT_DIM), 0.5)

    frames = record_episode(policy, str(path), seed=2, episode_steps=8)
    assert frames == 9 and seen == [(NUM_PREDATORS, OBS_DIM)] * 8
    assert path.stat().st_size > 1000
    import imageio.v2 as imageio
    first = imageio.mimread(str(path))[0]
    assert first.shape[:2] == (700, 700)


def test_render_frame_is_rgb():
    env = PredatorPrey(seed=1, render_mode="rgb_array")
    env.reset()
    frame = env.render_frame()
    env.close()
    assert frame.shape == (700, 700, 3) and frame.dtype == np.uint8 and frame.min() < frame.max()
