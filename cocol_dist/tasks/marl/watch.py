"""Rendering a finished predator-prey run: its saved policies acting in one episode (`watch`)."""
from __future__ import annotations

import os

import torch

from ...errors import UsageError
from .task import ActorCritic


def load_actors(run_dir: str):
    """The saved actors of a run: one per predator (centralized: its one actor for all three)."""
    from ...envs.predator_prey import NUM_PREDATORS
    models = os.path.join(run_dir, "models")
    files = sorted(f for f in os.listdir(models) if f.startswith("robot") and f.endswith(".pt")) \
        if os.path.isdir(models) else []
    if not files:
        raise UsageError(f"{models} holds no robot<i>.pt: did the run finish?")
    actors = []
    for f in files:
        model = ActorCritic()
        model.load_state_dict(torch.load(os.path.join(models, f), weights_only=True))
        actors.append(model.actor.eval())
    if len(actors) == 1:
        return actors[0]
    if len(actors) != NUM_PREDATORS:
        raise UsageError(f"{models} holds {len(actors)} robots; predator-prey needs {NUM_PREDATORS} (or 1)")
    return actors


def watch(run_dir: str, video: str, seed: int = 0, episode_steps: int = 50, envs: int = 0, world: int = 0) -> str:
    """Render one episode of a run's saved policies (mean actions) with mpe2's renderer.

    envs = 0: the episode runs in an mpe2 world; envs = N: in world `world` of N batched worlds (episode
    index `world` of a run seeded `seed`, the same spawn as the mpe2 world's episode `world`)."""
    actors = load_actors(run_dir)
    team = actors if isinstance(actors, list) else [actors] * 3

    def policy(obs):  # (..., 3, 12) -> (..., 3, 5)
        with torch.no_grad():
            obs = torch.as_tensor(obs)
            return torch.stack([a(obs[..., i, :]) for i, a in enumerate(team)], dim=-2).numpy()

    if envs:
        from ...envs.batched_predator_prey import record_batched_episode
        frames = record_batched_episode(policy, video, seed=seed, world=world, n_envs=envs,
                                        episode_steps=episode_steps)
    else:
        from ...envs.predator_prey import record_episode
        frames = record_episode(policy, video, seed=seed, episode_steps=episode_steps)
    print(f"[marl] wrote {video} ({frames} frames) from {run_dir}", flush=True)
    return video
