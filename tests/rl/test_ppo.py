"""cocol_dist.rl.ppo: networks, returns, losses, the collector, on the real predator-prey env."""

import os
import time

import numpy as np
import pytest
import torch

from cocol_dist.envs.predator_prey import PredatorPrey
from cocol_dist.rl import ppo
from cocol_dist.rl.ppo import (
    Actor, Batch, Critic, build_batch, collect, critic_loss, mlp, num_params, ppo_actor_loss,
    ppo_loss, ppo_update, rewards_to_go, team_policy,
)

EPISODE_STEPS = 50
SLOW = os.environ.get("COCOL_SLOW_TESTS") == "1"


@pytest.fixture(autouse=True)
def _seed_and_one_thread():
    """Seeded, single-threaded torch: these nets are tiny (64 wide), so intra-op threads only add
    synchronization, and on a busy 2-core machine they slow a PPO update down ~10x or more."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(threads)


def small_rollout(episodes=2, seed=0):
    torch.manual_seed(seed)
    actor = Actor()
    policy = team_policy(actor, torch.Generator().manual_seed(seed))
    return actor, collect(PredatorPrey(seed=seed), policy, episodes=episodes)


# ---- networks ----------------------------------------------------------------------------------

def test_parameter_counts_match_the_paper():
    assert num_params(Actor()) == 9477
    assert num_params(Critic()) == 9217
    layers = mlp([12, 64, 64, 64, 5])
    assert [type(m).__name__ for m in layers] == ["Linear", "ReLU"] * 3 + ["Linear"]


def test_gaussian_policy_log_prob_and_sampling():
    actor = Actor()
    obs = torch.randn(7, 12)
    act, logp = actor.act(obs, torch.Generator().manual_seed(1))
    assert act.shape == (7, 5) and logp.shape == (7,) and not logp.requires_grad
    ref = torch.distributions.MultivariateNormal(actor(obs), 0.5 * torch.eye(5))
    torch.testing.assert_close(actor.log_prob(obs, act), ref.log_prob(act))
    torch.testing.assert_close(logp, ref.log_prob(act).detach())
    again, _ = actor.act(obs, torch.Generator().manual_seed(1))
    assert torch.equal(act, again)
    single, single_logp = actor.act(np.zeros(12, dtype=np.float32))
    assert single.shape == (5,) and single_logp.shape == ()
    # The sample spreads with std sqrt(0.5) around the mean.
    many, _ = actor.act(torch.zeros(20000, 12), torch.Generator().manual_seed(2))
    spread = (many - actor(torch.zeros(1, 12)).detach()).std()
    assert float(spread) == pytest.approx(np.sqrt(0.5), rel=0.02)


# ---- returns and batches -----------------------------------------------------------------------

def test_rewards_to_go_by_hand():
    rtg = rewards_to_go([[1.0, 2.0, 3.0], [4.0]], gamma=0.5)
    np.testing.assert_allclose(rtg, [1 + 0.5 * 2 + 0.25 * 3, 2 + 0.5 * 3, 3.0, 4.0])
    rtg99 = rewards_to_go([[-1.0] * 3])
    np.testing.assert_allclose(rtg99, [-(1 + 0.99 + 0.99 ** 2), -(1 + 0.99), -1.0])


def test_build_batch_normalizes_detached_advantages():
    critic = Critic()
    n = 6
    obs, act, logp = torch.randn(n, 12), torch.randn(n, 5), torch.randn(n)
    batch = build_batch(critic, obs, act, logp, [[1.0, 0.0, 2.0], [0.5, -1.0, 3.0]], [1.5], 6)
    raw = batch.rtg - critic(obs).detach()
    torch.testing.assert_close(batch.advantages, (raw - raw.mean()) / (raw.std() + 1e-10))
    assert not batch.advantages.requires_grad and len(batch) == n
    assert batch.episode_returns == [1.5] and batch.env_steps == 6
    with pytest.raises(ValueError, match=r"obs \(6, 12\)"):
        build_batch(critic, obs[:5], act, logp, [[1.0] * 3, [1.0] * 3])


# ---- losses ------------------------------------------------------------------------------------

def _batch_at_old_policy(actor, advantages):
    obs = torch.randn(len(advantages), 12)
    act, logp = actor.act(obs)
    adv = torch.tensor(advantages)
    return Batch(obs, act, logp, rtg=torch.randn(len(advantages)), advantages=adv)


def test_actor_loss_at_the_old_policy_is_minus_mean_advantage():
    actor = Actor()
    batch = _batch_at_old_policy(actor, [1.0, 2.0, -3.0, 0.5])
    assert ppo_actor_loss(actor, batch).item() == pytest.approx(-np.mean([1.0, 2.0, -3.0, 0.5]), abs=1e-6)


def test_actor_loss_clips_the_ratio():
    actor = Actor()
    batch = _batch_at_old_policy(actor, [1.0, -1.0])
    batch.log_probs = batch.log_probs - np.log(2.0)  # ratio 2 for both samples
    # A > 0: min(2 A, 1.2 A) = 1.2; A < 0: min(-2, -1.2) = -2.
    assert ppo_actor_loss(actor, batch).item() == pytest.approx(-(1.2 - 2.0) / 2, abs=1e-5)


def test_ppo_loss_is_the_sum_and_one_backward_fills_both_networks():
    actor, critic = Actor(), Critic()
    batch = _batch_at_old_policy(actor, [1.0, -0.5, 0.2])
    loss = ppo_loss(actor, critic, batch)
    assert loss.item() == pytest.approx((ppo_actor_loss(actor, batch) + critic_loss(critic, batch)).item())
    torch.testing.assert_close(critic_loss(critic, batch), ((critic(batch.obs) - batch.rtg) ** 2).mean())
    loss.backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in actor.parameters())
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in critic.parameters())


def test_ppo_update_raises_the_probability_of_advantaged_actions():
    actor, critic = Actor(), Critic()
    batch = _batch_at_old_policy(actor, [1.0, -1.0] * 16)
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=ppo.LR)
    losses = ppo_update(actor, critic, batch, opt, epochs=5)
    assert len(losses) == 5 and losses[-1] < losses[0]
    delta = actor.log_prob(batch.obs, batch.actions).detach() - batch.log_probs
    assert float(delta[0::2].mean()) > 0 > float(delta[1::2].mean())


# ---- rollouts ----------------------------------------------------------------------------------

def test_collect_shapes_metric_and_batches():
    actor, ro = small_rollout(episodes=2)
    assert ro.obs.shape == (2, EPISODE_STEPS, 3, 12) and ro.actions.shape == (2, EPISODE_STEPS, 3, 5)
    assert ro.log_probs.shape == (2, EPISODE_STEPS, 3) and ro.rewards.shape == (2, EPISODE_STEPS)
    assert ro.env_steps == 100 and ro.paper_timesteps == 400
    np.testing.assert_allclose(ro.episode_returns, 3 * ro.rewards.sum(axis=1))
    # Stored log-probs are the policy's for the stored (unclipped) actions.
    obs, act, logp, rews = ro.predator(1)
    torch.testing.assert_close(actor.log_prob(obs, act).detach(), torch.as_tensor(logp),
                               atol=1e-4, rtol=1e-5)
    assert np.any(act < 0) or np.any(act > 1)
    critic = Critic()
    own = ro.predator_batch(1, critic)
    pooled = ro.pooled_batch(critic)
    assert len(own) == 100 and len(pooled) == 300
    torch.testing.assert_close(pooled.obs[100:200], own.obs)
    torch.testing.assert_close(pooled.rtg[100:200], own.rtg)
    np.testing.assert_allclose(own.rtg[:EPISODE_STEPS].numpy(), rewards_to_go([rews[0]]), rtol=1e-6)
    with pytest.raises(IndexError):
        ro.predator(3)


def test_team_policy_with_one_actor_per_robot():
    actors = [Actor() for _ in range(3)]
    obs = np.random.default_rng(0).normal(size=(3, 12)).astype(np.float32)
    act, logp = team_policy(actors, torch.Generator().manual_seed(0))(obs)
    assert act.shape == (3, 5) and logp.shape == (3,)
    for i, actor in enumerate(actors):
        assert actor.log_prob(obs[i], act[i]).item() == pytest.approx(float(logp[i]), abs=1e-4)
    with pytest.raises(ValueError, match="2 actors for 3 predators"):
        team_policy(actors[:2])(obs)


def test_collect_names_the_expected_shapes():
    env = PredatorPrey(seed=0, episode_steps=3)
    with pytest.raises(ValueError, match=r"actions \(3, 5\) and log_probs \(3,\)"):
        collect(env, lambda obs: (np.zeros((5,)), np.zeros(3)), episodes=1)


def test_collect_is_reproducible_with_identical_seeds():
    _, a = small_rollout(episodes=1, seed=3)
    _, b = small_rollout(episodes=1, seed=3)
    np.testing.assert_array_equal(a.obs, b.obs)
    np.testing.assert_array_equal(a.rewards, b.rewards)


def test_one_iteration_timing(capsys):
    """Times one paper-sized iteration (14 episodes x 50 cycles) and one 5-epoch pooled update."""
    actor, critic = Actor(), Critic()
    env = PredatorPrey(seed=0)
    policy = team_policy(actor, torch.Generator().manual_seed(0))
    t0 = time.perf_counter()
    ro = collect(env, policy, episodes=ppo.EPISODES_PER_ITERATION)
    t1 = time.perf_counter()
    batch = ro.pooled_batch(critic)
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=ppo.LR)
    ppo_update(actor, critic, batch, opt, epochs=ppo.EPOCHS)
    t2 = time.perf_counter()
    assert ro.env_steps == 700 and ro.paper_timesteps == 2800 and len(batch) == 2100
    with capsys.disabled():
        print(f"\n[timing] 14-episode rollout {t1 - t0:.2f} s, 5-epoch pooled PPO update "
              f"({len(batch)} transitions) {t2 - t1:.3f} s")


# ---- training ----------------------------------------------------------------------------------

def _pooled_training(iterations, episodes, seed=0):
    """Centralized PPO as in the paper's baseline: one actor and critic on all predators' data.

    Returns (actor, critic, avg_ep_rews per iteration, first batch, critic loss on it before
    any update)."""
    torch.manual_seed(seed)
    actor, critic = Actor(), Critic()
    opt = torch.optim.Adam([*actor.parameters(), *critic.parameters()], lr=ppo.LR)
    env = PredatorPrey(seed=seed)
    policy = team_policy(actor, torch.Generator().manual_seed(seed))
    history, first, first_loss = [], None, None
    for _ in range(iterations):
        ro = collect(env, policy, episodes=episodes)
        batch = ro.pooled_batch(critic)
        if first is None:
            first, first_loss = batch, critic_loss(critic, batch).item()
        losses = ppo_update(actor, critic, batch, opt, epochs=ppo.EPOCHS)
        assert np.all(np.isfinite(losses))
        history.append(ro.avg_episode_return)
    return actor, critic, history, first, first_loss


def _uniform_random_policy(seed):
    rng = np.random.default_rng(seed)
    return lambda obs: (rng.uniform(0.0, 1.0, (3, 5)), np.zeros(3))


def test_short_training_runs_and_fits_the_critic():
    """The loop's mechanics on the real env (a few iterations cannot show a policy gain: see below)."""
    actor, critic, history, first, first_loss = _pooled_training(iterations=3, episodes=2)
    assert len(history) == 3 and all(np.isfinite(history))
    assert critic_loss(critic, first).item() < first_loss


@pytest.mark.skipif(not SLOW, reason="about 3 minutes on 2 cores: set COCOL_SLOW_TESTS=1")
def test_paper_ppo_beats_a_random_policy():
    """Paper hyperparameters (14 episodes/iteration, Adam 3e-4, 5 epochs), 250 iterations (700k
    env cycles): the avg_ep_rews climbs from about -92 to about -75 (about -40 after 650)."""
    iterations = 250
    actor, _, history, _, _ = _pooled_training(iterations=iterations, episodes=ppo.EPISODES_PER_ITERATION)
    eval_episodes, eval_seed = 28, 123
    trained = collect(PredatorPrey(seed=eval_seed), team_policy(actor, torch.Generator().manual_seed(1)),
                      episodes=eval_episodes).avg_episode_return
    random = collect(PredatorPrey(seed=eval_seed), _uniform_random_policy(1),
                     episodes=eval_episodes).avg_episode_return
    print(f"\n[training] random {random:.1f}, first 20 it {np.mean(history[:20]):.1f}, "
          f"last 20 it {np.mean(history[-20:]):.1f}, trained eval {trained:.1f}")
    assert trained > random + 8.0
    assert np.mean(history[-20:]) > np.mean(history[:20]) + 8.0


# ---- batched worlds ------------------------------------------------------------------------------

def test_collect_batched_replays_the_mpe2_rollout():
    """Mean actions of one actor: 4 episodes in 2 batched worlds = the same 4 episodes stepped in mpe2."""
    from cocol_dist.envs.batched_predator_prey import BatchedPredatorPrey
    from cocol_dist.rl.ppo import collect_batched
    actor = Actor()

    def mean_policy(obs):
        with torch.no_grad():
            action = actor(torch.as_tensor(obs))
        return action.numpy(), np.zeros(action.shape[:-1], dtype=np.float32)

    seq = collect(PredatorPrey(seed=3), mean_policy, episodes=4)
    bat = collect_batched(BatchedPredatorPrey(2, seed=3), mean_policy, episodes=4)
    assert bat.obs.shape == seq.obs.shape == (4, EPISODE_STEPS, 3, 12) and bat.env_steps == seq.env_steps
    np.testing.assert_allclose(bat.obs, seq.obs, atol=1e-6, rtol=0)
    np.testing.assert_allclose(bat.rewards, seq.rewards, atol=1e-6, rtol=0)
    np.testing.assert_allclose(bat.episode_returns, seq.episode_returns, atol=1e-5, rtol=0)
    # sampled actions through team_policy: per-predator actors on (N, 3, 12), shapes of the batch
    sampled = collect_batched(BatchedPredatorPrey(2, seed=3), team_policy([Actor() for _ in range(3)],
                                                                           torch.Generator().manual_seed(0)), 2)
    batch = sampled.predator_batch(1, Critic())
    assert len(batch) == 2 * EPISODE_STEPS and sampled.log_probs.shape == (2, EPISODE_STEPS, 3)
    with pytest.raises(ValueError, match="multiple of the 2 batched worlds"):
        collect_batched(BatchedPredatorPrey(2, seed=3), mean_policy, episodes=3)
