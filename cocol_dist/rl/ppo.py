"""PPO for the predator-prey experiment, PPO-for-Beginners style (experiment-spec §5.2-5.3).

Framework-agnostic building blocks: networks, Monte-Carlo rewards-to-go (gamma 0.99, no GAE, no
entropy bonus), the clipped actor loss and the critic MSE, and a rollout collector that does not
care how actions are chosen.  Nothing here talks to torch.distributed: a decentralized runner
plugs its own action exchange into `collect` and its own optimizer/consensus step around
`ppo_loss`; `ppo_update` is the plain full-batch Adam loop of the centralized baseline.

Bookkeeping vs the paper.  The paper steps PettingZoo's AEC API and, because the first reward of
each agent is dropped, stores 50/49/49 transitions for predators 0/1/2 per 50-cycle episode.  The
parallel API pairs every (obs, action) with the reward of the cycle that action was applied in,
so here every predator keeps all 50 transitions per episode (700 per predator per 14-episode
iteration instead of 700/686/686).  The reward metric follows the paper: an episode's return is
the sum over the episode of all three predators' (identical, shared) rewards, i.e. 3 * sum_t r_t,
and ``Rollout.paper_timesteps`` counts 4 AEC steps per cycle (200 per episode) like its logs.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Callable, Sequence

import numpy as np
import torch
from torch import nn

# Shapes of the predator-prey task (cocol_dist.envs.predator_prey); repeated here so that this
# module does not import the simulator.
NUM_AGENTS = 3
OBS_DIM = 12
ACT_DIM = 5
AEC_STEPS_PER_CYCLE = 4  # 3 predators + the prey: the paper's "timesteps" unit

HIDDEN = (64, 64, 64)
ACTOR_SIZES = (OBS_DIM, *HIDDEN, ACT_DIM)  # 9,477 parameters
CRITIC_SIZES = (OBS_DIM, *HIDDEN, 1)  # 9,217 parameters
ACTION_VAR = 0.5  # fixed Gaussian covariance 0.5 * I
GAMMA = 0.99
CLIP = 0.2
ADV_EPS = 1e-10
EPISODES_PER_ITERATION = 14
EPOCHS = 5  # n_updates_per_iteration of the distributed runs (centralized main.py: 10)
LR = 3e-4


def mlp(sizes: Sequence[int]) -> nn.Sequential:
    """FFReLUNet: Linear layers with ReLU between them and a linear output."""
    if len(sizes) < 2:
        raise ValueError(f"mlp needs at least input and output sizes, got {list(sizes)}")
    layers: list[nn.Module] = []
    for i, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(n_in, n_out))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def num_params(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def _as_tensor(x) -> torch.Tensor:
    """float32 tensor from a tensor or anything array-like (env observations are numpy)."""
    if torch.is_tensor(x):
        return x.to(torch.float32)
    return torch.as_tensor(np.asarray(x, dtype=np.float32))


class Actor(nn.Module):
    """Gaussian policy N(mean=mlp(obs), 0.5 * I); the covariance is fixed, not learned."""

    def __init__(self, sizes: Sequence[int] = ACTOR_SIZES, action_var: float = ACTION_VAR) -> None:
        super().__init__()
        self.net = mlp(sizes)
        self.act_dim = sizes[-1]
        self.action_var = float(action_var)
        self._std = math.sqrt(self.action_var)
        self._log_norm = -0.5 * self.act_dim * math.log(2.0 * math.pi * self.action_var)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """Mean action."""
        return self.net(obs)

    def log_prob(self, obs, actions) -> torch.Tensor:
        """Differentiable log pi(actions | obs), shape obs.shape[:-1]; equals MultivariateNormal's."""
        mean = self.net(_as_tensor(obs))
        diff = _as_tensor(actions) - mean
        return self._log_norm - 0.5 * (diff * diff).sum(-1) / self.action_var

    @torch.no_grad()
    def act(self, obs, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Sample an action for obs (..., 12); returns (action (..., 5), log_prob (...)).

        The log-prob is of the raw sample: the env clips to [0, 1] afterwards, and the unclipped
        action is what must be stored so that `log_prob` reproduces it during the update.
        """
        mean = self.net(_as_tensor(obs))
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        action = mean + self._std * noise
        log_prob = self._log_norm - 0.5 * (noise * noise).sum(-1)
        return action, log_prob


class Critic(nn.Module):
    """State-value network V(obs)."""

    def __init__(self, sizes: Sequence[int] = CRITIC_SIZES) -> None:
        super().__init__()
        if sizes[-1] != 1:
            raise ValueError(f"a critic outputs one value, got sizes {list(sizes)}")
        self.net = mlp(sizes)

    def forward(self, obs) -> torch.Tensor:
        """Values, shape obs.shape[:-1]."""
        return self.net(_as_tensor(obs)).squeeze(-1)


def rewards_to_go(episode_rewards: Sequence[Sequence[float] | np.ndarray], gamma: float = GAMMA) -> np.ndarray:
    """Discounted Monte-Carlo returns G_t = r_t + gamma G_{t+1}, per episode, concatenated."""
    out = []
    for rewards in episode_rewards:
        rtg = np.empty(len(rewards), dtype=np.float64)
        running = 0.0
        for t in range(len(rewards) - 1, -1, -1):
            running = float(rewards[t]) + gamma * running
            rtg[t] = running
        out.append(rtg)
    return np.concatenate(out) if out else np.zeros(0)


@dataclass
class Batch:
    """One PPO batch; `advantages` are fixed at creation (V detached, then normalized)."""

    obs: torch.Tensor  # (N, 12)
    actions: torch.Tensor  # (N, 5), unclipped samples
    log_probs: torch.Tensor  # (N,), of the policy that collected them
    rtg: torch.Tensor  # (N,)
    advantages: torch.Tensor  # (N,), (A - mean) / (std + 1e-10)
    episode_returns: list[float] = field(default_factory=list)
    env_steps: int = 0

    def __len__(self) -> int:
        return self.obs.shape[0]


def normalize_advantages(adv: torch.Tensor) -> torch.Tensor:
    """(A - mean) / (std + 1e-10), std unbiased as in PPO-for-Beginners."""
    return (adv - adv.mean()) / (adv.std() + ADV_EPS)


def build_batch(critic: Critic, obs, actions, log_probs, episode_rewards: Sequence[Sequence[float] | np.ndarray],
                episode_returns: Sequence[float] = (), env_steps: int = 0,
                gamma: float = GAMMA) -> Batch:
    """Batch from flat transitions (episodes concatenated in order) and their per-episode rewards."""
    rtg = torch.as_tensor(rewards_to_go(episode_rewards, gamma), dtype=torch.float32)
    obs_t, act_t, logp_t = _as_tensor(obs), _as_tensor(actions), _as_tensor(log_probs)
    n = rtg.shape[0]
    if obs_t.shape != (n, OBS_DIM) or act_t.shape != (n, ACT_DIM) or logp_t.shape != (n,):
        raise ValueError(f"expected obs ({n}, {OBS_DIM}), actions ({n}, {ACT_DIM}), log_probs ({n},)"
                         f" for {n} rewards; got {tuple(obs_t.shape)}, {tuple(act_t.shape)},"
                         f" {tuple(logp_t.shape)}")
    if n < 2:
        raise ValueError(f"advantage normalization needs at least 2 transitions, got {n}")
    with torch.no_grad():
        adv = normalize_advantages(rtg - critic(obs_t))
    return Batch(obs_t, act_t, logp_t, rtg, adv, list(map(float, episode_returns)), int(env_steps))


def ppo_actor_loss(actor: Actor, batch: Batch, clip: float = CLIP) -> torch.Tensor:
    """-mean(min(r A, clip(r, 1 - clip, 1 + clip) A)), r = pi / pi_old."""
    ratio = torch.exp(actor.log_prob(batch.obs, batch.actions) - batch.log_probs)
    surr = torch.min(ratio * batch.advantages,
                     torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * batch.advantages)
    return -surr.mean()


def critic_loss(critic: Critic, batch: Batch) -> torch.Tensor:
    """MSE(V(obs), rewards-to-go)."""
    return nn.functional.mse_loss(critic(batch.obs), batch.rtg)


def ppo_loss(actor: Actor, critic: Critic, batch: Batch, clip: float = CLIP) -> torch.Tensor:
    """Actor + critic loss; their parameters are disjoint, so one backward fills both gradients."""
    return ppo_actor_loss(actor, batch, clip) + critic_loss(critic, batch)


def ppo_update(actor: Actor, critic: Critic, batch: Batch, optimizer: torch.optim.Optimizer,
               epochs: int = EPOCHS, clip: float = CLIP) -> list[float]:
    """Full-batch PPO (no minibatches): `epochs` steps of `optimizer` over both networks' parameters.

    Returns the loss before each step.
    """
    losses = []
    for _ in range(epochs):
        optimizer.zero_grad()
        loss = ppo_loss(actor, critic, batch, clip)
        loss.backward()
        optimizer.step()
        losses.append(float(loss.detach()))
    return losses


ChooseActions = Callable[[np.ndarray], "tuple[np.ndarray, np.ndarray]"]


@dataclass
class Rollout:
    """Transitions of one iteration, indexed [episode, cycle, predator]."""

    obs: np.ndarray  # (E, T, 3, 12) float32
    actions: np.ndarray  # (E, T, 3, 5) float32, as chosen (before the env's clipping)
    log_probs: np.ndarray  # (E, T, 3) float32
    rewards: np.ndarray  # (E, T) float64, the shared reward every predator received
    episode_returns: list[float]  # per episode: all 3 predators' rewards summed (avg_ep_rews)
    env_steps: int  # env cycles (E * T)

    @property
    def paper_timesteps(self) -> int:
        """The paper's logged timesteps: 4 AEC steps per cycle (200 per episode)."""
        return self.env_steps * AEC_STEPS_PER_CYCLE

    @property
    def avg_episode_return(self) -> float:
        return float(np.mean(self.episode_returns))

    def predator(self, i: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, list[np.ndarray]]:
        """Predator i's flat (obs (E*T, 12), actions (E*T, 5), log_probs (E*T,)) and its
        per-episode reward sequences (E arrays of length T)."""
        n_agents = self.obs.shape[2]
        if not 0 <= i < n_agents:
            raise IndexError(f"predator index must be in [0, {n_agents}), got {i}")
        return (self.obs[:, :, i].reshape(-1, self.obs.shape[-1]),
                self.actions[:, :, i].reshape(-1, self.actions.shape[-1]),
                self.log_probs[:, :, i].reshape(-1),
                list(self.rewards))

    def predator_batch(self, i: int, critic: Critic, gamma: float = GAMMA) -> Batch:
        """One robot's own batch (decentralized runs: advantages normalized per node)."""
        obs, act, logp, rews = self.predator(i)
        return build_batch(critic, obs, act, logp, rews, self.episode_returns, self.env_steps, gamma)

    def pooled_batch(self, critic: Critic, gamma: float = GAMMA) -> Batch:
        """All predators' transitions in one batch (centralized baseline), predator-major."""
        parts = [self.predator(i) for i in range(self.obs.shape[2])]
        return build_batch(critic, np.concatenate([p[0] for p in parts]),
                           np.concatenate([p[1] for p in parts]),
                           np.concatenate([p[2] for p in parts]),
                           [r for p in parts for r in p[3]],
                           self.episode_returns, self.env_steps, gamma)


def collect(env, choose_actions: ChooseActions, episodes: int = EPISODES_PER_ITERATION) -> Rollout:
    """Run `episodes` full episodes; `choose_actions(obs (3, 12)) -> (actions (3, 5), log_probs (3,))`.

    `env` is a `PredatorPrey` (any object with ``reset() -> obs`` and ``step(actions) ->
    (obs, reward, info)`` with ``info["done"]``).  How actions are chosen is the caller's business:
    one shared actor, three actors in one process, or this robot's actor plus an exchange with
    the other processes; every copy of the env must be fed the same team actions.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    obs_l, act_l, logp_l, rew_l = [], [], [], []
    for _ in range(episodes):
        obs = env.reset()
        ep_obs, ep_act, ep_logp, ep_rew = [], [], [], []
        done = False
        while not done:
            actions, log_probs = choose_actions(obs)
            actions = np.asarray(actions, dtype=np.float32)
            log_probs = np.asarray(log_probs, dtype=np.float32)
            if actions.shape != (obs.shape[0], ACT_DIM) or log_probs.shape != (obs.shape[0],):
                raise ValueError(f"choose_actions must return actions ({obs.shape[0]}, {ACT_DIM}) "
                                 f"and log_probs ({obs.shape[0]},), got {actions.shape} and "
                                 f"{log_probs.shape}")
            ep_obs.append(obs)
            ep_act.append(actions)
            ep_logp.append(log_probs)
            obs, reward, info = env.step(actions)
            ep_rew.append(reward)
            done = info["done"]
        obs_l.append(np.stack(ep_obs))
        act_l.append(np.stack(ep_act))
        logp_l.append(np.stack(ep_logp))
        rew_l.append(np.asarray(ep_rew, dtype=np.float64))
    if len({len(r) for r in rew_l}) != 1:
        raise ValueError("episodes of different lengths: the env must cut every episode at the "
                         "same number of cycles")
    rewards = np.stack(rew_l)
    n_agents = obs_l[0].shape[1]
    return Rollout(np.stack(obs_l), np.stack(act_l), np.stack(logp_l), rewards,
                   [float(n_agents * r.sum()) for r in rewards], int(rewards.size))


def collect_batched(env, choose_actions: ChooseActions, episodes: int = EPISODES_PER_ITERATION) -> Rollout:
    """`collect` for N batched worlds (`BatchedPredatorPrey`): `episodes` episodes, N at a time.

    `choose_actions(obs (N, 3, 12) tensor) -> (actions (N, 3, 5), log_probs (N, 3))`.  Episodes must be
    a multiple of the env's `n_envs`; world w of the b-th batch is episode b * N + w of the rollout, so
    the Rollout has the same layout as `collect`'s.
    """
    n = env.n_envs
    if episodes < 1 or episodes % n:
        raise ValueError(f"episodes must be a positive multiple of the {n} batched worlds, got {episodes}")
    obs_l, act_l, logp_l, rew_l = [], [], [], []
    for _ in range(episodes // n):
        obs = env.reset()
        ep_obs, ep_act, ep_logp, ep_rew = [], [], [], []
        done = False
        while not done:
            chosen, chosen_log_probs = choose_actions(obs)
            actions = torch.as_tensor(chosen, dtype=torch.float32)
            log_probs = torch.as_tensor(chosen_log_probs, dtype=torch.float32)
            if actions.shape != (n, obs.shape[1], ACT_DIM) or log_probs.shape != (n, obs.shape[1]):
                raise ValueError(f"choose_actions must return actions ({n}, {obs.shape[1]}, {ACT_DIM}) and "
                                 f"log_probs ({n}, {obs.shape[1]}), got {tuple(actions.shape)} and "
                                 f"{tuple(log_probs.shape)}")
            ep_obs.append(obs.cpu())
            ep_act.append(actions)
            ep_logp.append(log_probs)
            obs, reward, info = env.step(actions)
            ep_rew.append(reward.cpu())
            done = info["done"]
        # (T, N, ...) -> (N, T, ...): world w's episode is row w
        obs_l.append(torch.stack(ep_obs, 1))
        act_l.append(torch.stack(ep_act, 1))
        logp_l.append(torch.stack(ep_logp, 1))
        rew_l.append(torch.stack(ep_rew, 1))
    rewards = torch.cat(rew_l).numpy()
    n_agents = obs_l[0].shape[2]
    return Rollout(torch.cat(obs_l).numpy(), torch.cat(act_l).numpy(), torch.cat(logp_l).numpy(), rewards,
                   [float(n_agents * r.sum()) for r in rewards], int(rewards.size))


def team_policy(actors: Actor | Sequence[Actor],
                generator: torch.Generator | None = None) -> ChooseActions:
    """choose_actions for a single process: one shared actor for all predators, or one each.

    Works for one world (obs (3, 12)) and for batched worlds (obs (N, 3, 12), numpy or tensor).
    """
    def choose(obs) -> tuple[np.ndarray, np.ndarray]:
        if isinstance(actors, Actor):
            action, logp = actors.act(obs, generator)
        else:
            if len(actors) != obs.shape[-2]:
                raise ValueError(f"{len(actors)} actors for {obs.shape[-2]} predators")
            pairs = [a.act(obs[..., i, :], generator) for i, a in enumerate(actors)]
            action = torch.stack([p[0] for p in pairs], dim=-2)
            logp = torch.stack([p[1] for p in pairs], dim=-1)
        return action.numpy(), logp.numpy()
    return choose
