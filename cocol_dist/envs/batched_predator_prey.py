"""The paper's predator-prey world (experiment-spec §5.1) stepped as tensors: N worlds at once.

A line-by-line port of the mpe2 code that `cocol_dist.envs.predator_prey` runs today (mpe2's
`World.step`, `SimpleEnv._set_action`, `simple_tag`'s collision test and our `PaperTagScenario`
reward and observation), batched over a leading world dimension:

* 3 predators (size 0.075, accel 3, max speed 1.0) and 1 prey (size 0.05, accel 4, max speed 1.3),
  8 fixed collidable immovable landmarks of radius 0.2 at `LANDMARK_POSITIONS`;
* dt 0.1, damping 0.25, soft contacts: force = 100 * delta / dist * k * logaddexp(0, -(dist - dmin) / k)
  with k = 1e-3, between every pair of colliding entities, landmarks pushing agents but never moving;
* velocity clipped to the max speed after integration (mpe2's order: position with the old velocity,
  then damping, then force);
* predator actions in the paper's slots (no-op, +x, -x, +y, -y), clipped to [0, 1] and cast to float32
  like the library's Box, force = accel * (a1 - a2, a3 - a4) with the difference taken in float32 as
  mpe2 does;
* the heuristic prey (`predator_prey.heuristic_prey_action`) from the state before the step;
* shared predator reward -0.1 * sum |adv - prey| + 10 * captures, 12-d float32 observations
  [own vel, own pos, other agents' relative positions, prey vel];
* episodes of `episode_steps` cycles (the paper: 50 cycles = 200 AEC steps); all N worlds start and end
  their episodes together.

Spawns. World w of the b-th batch of episodes after construction is episode index b * N + w of the
run, and it spawns exactly where `PredatorPrey(seed)` spawns that episode: the same library seed
(`episode_seed`) and the same generator (gymnasium's `np_random`, agents drawn uniform in [-1, 1]^2 in
order, at rest). So with the same actions the batched worlds replay mpe2's episodes; the tests check
observations, rewards and captures agree to 1e-6 over full episodes (in practice they agree to the
last bit or within a few ulps: the operations and their order are mpe2's).

Everything is float64 (as mpe2's numpy state) on `device` (CPU by default).
"""
from __future__ import annotations

import hashlib
from typing import Any, Callable

import numpy as np
import numpy.typing as npt
import torch

from .predator_prey import (
    ACT_DIM, ACTION_HIGH, ACTION_LOW, CAPTURE_REWARD, CONTACT_FORCE, CONTACT_MARGIN, DAMPING,
    DEFAULT_EPISODE_STEPS, DISTANCE_WEIGHT, DT, LANDMARK_POSITIONS, LANDMARK_SIZE, MINUS_X, MINUS_Y,
    NUM_PREDATORS, NUM_PREY, PLUS_X, PLUS_Y, PREDATOR_ACCEL, PREDATOR_MAX_SPEED, PREDATOR_SIZE,
    PREY_ACCEL, PREY_BOUND, PREY_MAX_SPEED, PREY_SIZE, SPAWN_RANGE, episode_seed,
)

NUM_AGENTS = NUM_PREDATORS + NUM_PREY  # predators 0-2, then the prey (mpe2's agent order)
NUM_LANDMARKS = len(LANDMARK_POSITIONS)
NUM_ENTITIES = NUM_AGENTS + NUM_LANDMARKS  # mpe2's world.entities: agents, then landmarks
PREY = NUM_PREDATORS  # index of the prey among the agents


def spawn_positions(seed: int, episodes) -> np.ndarray:
    """(len(episodes), 4, 2) float64 spawn positions of the given episode indices of a run seeded `seed`.

    The same numbers mpe2 draws in `PredatorPrey(seed)`'s reset of that episode: gymnasium's
    `np_random(episode_seed(seed, e))`, one uniform(-1, 1, 2) per agent in agent order.
    """
    from gymnasium.utils import seeding

    out = np.empty((len(episodes), NUM_AGENTS, 2))
    for i, e in enumerate(episodes):
        rng, _ = seeding.np_random(episode_seed(seed, int(e)))
        out[i] = rng.uniform(-SPAWN_RANGE, SPAWN_RANGE, NUM_AGENTS * 2).reshape(NUM_AGENTS, 2)
    return out


class BatchedPredatorPrey:
    """N predator-prey worlds stepped together; one `step` is one env cycle of every world.

    ``reset()`` starts the next N episodes (episode indices ``episode_index .. episode_index + N - 1``
    of the run) and returns the predators' observations (N, 3, 12) float32; ``step(actions (N, 3, 5))``
    returns (obs (N, 3, 12) float32, shared reward (N,) float64, info) with info ``cycle``, ``done``
    (every world finished its episode: call `reset`) and ``captures`` (N,) int64.  Inputs may be
    tensors or numpy arrays; outputs are tensors on `device`.
    """

    def __init__(self, n_envs: int, seed: int, episode_steps: int = DEFAULT_EPISODE_STEPS,
                 device: str | torch.device = "cpu") -> None:
        if n_envs < 1:
            raise ValueError(f"n_envs must be >= 1, got {n_envs}")
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        self.n_envs, self.seed, self.episode_steps = int(n_envs), int(seed), int(episode_steps)
        self.device = torch.device(device)
        f64: dict[str, Any] = dict(dtype=torch.float64, device=self.device)
        # Internal layout: coordinate, agent (or entity), world — the world index innermost, so every
        # elementwise kernel runs over N contiguous values.  `pos`/`vel` give the (N, 4, 2) views.
        self._landmarks = torch.tensor(LANDMARK_POSITIONS, **f64).T[:, :, None]  # (2, 8, 1)
        agent_sizes = [PREDATOR_SIZE] * NUM_PREDATORS + [PREY_SIZE] * NUM_PREY
        sizes = torch.tensor(agent_sizes + [LANDMARK_SIZE] * NUM_LANDMARKS, **f64)
        # (4, 12, 1) minimum distances agent i - entity j
        self._dist_min = (sizes[:NUM_AGENTS, None] + sizes[None, :])[:, :, None]
        # 1 where entity j is agent i itself: its zero distance becomes 1 so that delta / dist = 0 / 1 = 0
        self._self = torch.eye(NUM_AGENTS, NUM_ENTITIES, **f64)[:, :, None]
        self._accel = torch.tensor([PREDATOR_ACCEL] * NUM_PREDATORS + [PREY_ACCEL] * NUM_PREY, **f64)[:, None]
        self._max_speed = torch.tensor([PREDATOR_MAX_SPEED] * NUM_PREDATORS + [PREY_MAX_SPEED] * NUM_PREY,
                                       **f64)[:, None]
        self._capture_dist = PREDATOR_SIZE + PREY_SIZE
        # others' order in each predator's observation: every other agent, in agent order
        self._others = torch.tensor([[j for j in range(NUM_AGENTS) if j != i] for i in range(NUM_PREDATORS)],
                                    device=self.device)
        self._zero = torch.zeros((), **f64)
        self._p = torch.zeros(2, NUM_AGENTS, self.n_envs, **f64)
        self._v = torch.zeros(2, NUM_AGENTS, self.n_envs, **f64)
        self.episode_index = 0  # index of the first episode the next reset() starts
        self.cycle: int | None = None  # env cycles into the current episodes; None before the first reset

    @property
    def pos(self) -> torch.Tensor:
        """(N, 4, 2) positions (a view): predators 0-2, then the prey."""
        return self._p.permute(2, 1, 0)

    @property
    def vel(self) -> torch.Tensor:
        """(N, 4, 2) velocities (a view)."""
        return self._v.permute(2, 1, 0)

    @property
    def landmarks(self) -> torch.Tensor:
        """(8, 2) landmark positions."""
        return self._landmarks[:, :, 0].T

    # -- episodes ----------------------------------------------------------------------------------
    def reset(self, seed: int | None = None, episode: int | None = None) -> torch.Tensor:
        """Start the next N episodes; ``seed`` restarts the run (episode index 0), ``episode`` jumps there."""
        if seed is not None:
            self.seed, self.episode_index = int(seed), 0
        if episode is not None:
            self.episode_index = int(episode)
        start = self.episode_index
        spawn = spawn_positions(self.seed, range(start, start + self.n_envs))
        self.set_state(torch.from_numpy(spawn), torch.zeros(self.n_envs, NUM_AGENTS, 2, dtype=torch.float64))
        self.episode_index += self.n_envs
        return self.observations()

    def set_state(self, pos, vel, cycle: int = 0) -> None:
        """Place every agent: pos, vel (N, 4, 2) (predators 0-2, then the prey); starts an episode at `cycle`."""
        pos = torch.as_tensor(pos, dtype=torch.float64).to(self.device)
        vel = torch.as_tensor(vel, dtype=torch.float64).to(self.device)
        shape = (self.n_envs, NUM_AGENTS, 2)
        if tuple(pos.shape) != shape or tuple(vel.shape) != shape:
            raise ValueError(f"pos and vel must have shape {shape}, got {tuple(pos.shape)} and {tuple(vel.shape)}")
        self._p = pos.permute(2, 1, 0).contiguous()
        self._v = vel.permute(2, 1, 0).contiguous()
        self.cycle = int(cycle)

    # -- dynamics ----------------------------------------------------------------------------------
    def _prey_slots(self):
        """The heuristic prey's (+x, -x, +y, -y) slots, each (N,) float64 (`heuristic_prey_action`, batched)."""
        prey = self._p[:, PREY]  # (2, N)
        d = self._p[:, :NUM_PREDATORS] - prey[:, None]  # (2, 3, N)
        dist = torch.sqrt(d[0] * d[0] + d[1] * d[1])  # (3, N)
        nearest = torch.gather(self._p[:, :NUM_PREDATORS], 1,
                               torch.argmin(dist, dim=0)[None, None].expand(2, 1, -1))[:, 0]  # (2, N)
        away = prey - nearest
        scale = away.abs().amax(dim=0)  # (N,)
        moving = scale > 0.0
        away = torch.where(moving, away / torch.where(moving, scale, 1.0), self._zero)
        plus, minus = away.clamp(min=0.0), (-away).clamp(min=0.0)
        plus = torch.where(prey >= PREY_BOUND, self._zero, plus)
        minus = torch.where(prey <= -PREY_BOUND, self._zero, minus)
        return plus[0], minus[0], plus[1], minus[1]

    def prey_actions(self) -> torch.Tensor:
        """(N, 5) float64 heuristic prey actions for the current state, in the paper's slots."""
        act = torch.zeros(self.n_envs, ACT_DIM, dtype=torch.float64, device=self.device)
        act[:, PLUS_X], act[:, MINUS_X], act[:, PLUS_Y], act[:, MINUS_Y] = self._prey_slots()
        return act

    def step(self, actions) -> tuple[torch.Tensor, torch.Tensor, dict[str, Any]]:
        """One env cycle of every world: the predators' actions (N, 3, 5) plus the heuristic prey."""
        act = torch.as_tensor(actions).to(self.device)
        if tuple(act.shape) != (self.n_envs, NUM_PREDATORS, ACT_DIM):
            raise ValueError(f"actions must have shape ({self.n_envs}, {NUM_PREDATORS}, {ACT_DIM}) (world, predator, "
                             f"slot: no-op, +x, -x, +y, -y), got {tuple(act.shape)}")
        if not bool(torch.isfinite(act).all()):
            raise ValueError("actions must be finite")
        if self.cycle is None or self.cycle >= self.episode_steps:
            raise RuntimeError("episodes over (or never started): call reset() before step()")
        # The library's float32 Box, clipped; mpe2 takes the +/- differences in float32, then float64.
        a32 = act.to(torch.float64).clamp(ACTION_LOW, ACTION_HIGH).to(torch.float32).permute(2, 1, 0)  # (5, 3, N)
        px, mx, py, my = (s.to(torch.float32) for s in self._prey_slots())
        u = torch.stack([torch.cat([a32[PLUS_X] - a32[MINUS_X], (px - mx)[None]]),
                         torch.cat([a32[PLUS_Y] - a32[MINUS_Y], (py - my)[None]])])  # (2, 4, N)
        force = u.to(torch.float64) * self._accel

        # Soft contacts of each agent with every entity (agents, then landmarks), summed in mpe2's order.
        entities = torch.cat([self._p, self._landmarks.expand(2, NUM_LANDMARKS, self.n_envs)], dim=1)  # (2, 12, N)
        delta = self._p[:, :, None] - entities[:, None]  # (2, 4, 12, N)
        dist = torch.sqrt(delta[0] * delta[0] + delta[1] * delta[1])  # (4, 12, N)
        k = CONTACT_MARGIN
        penetration = torch.logaddexp(self._zero, -(dist - self._dist_min) / k) * k
        contact = CONTACT_FORCE * delta / (dist + self._self) * penetration
        for j in range(NUM_ENTITIES):
            force = contact[:, :, j] + force

        # Integrate (every agent is movable, mass 1), then clip speeds.
        self._p = self._p + self._v * DT
        vel = self._v * (1 - DAMPING)
        vel = vel + force * DT
        speed = torch.sqrt(vel[0] * vel[0] + vel[1] * vel[1])  # (4, N)
        self._v = torch.where(speed > self._max_speed, vel / speed * self._max_speed, vel)
        self.cycle += 1

        # Shared predator reward and captures, in the scenario's order (prey outer, predators inner).
        d = self._p[:, :NUM_PREDATORS] - self._p[:, PREY:PREY + 1]  # (2, 3, N)
        dist = torch.sqrt(d[0] * d[0] + d[1] * d[1])  # (3, N)
        caught = dist < self._capture_dist
        bonus = torch.where(caught, CAPTURE_REWARD, 0.0).to(torch.float64)
        reward = torch.zeros(self.n_envs, dtype=torch.float64, device=self.device)
        for i in range(NUM_PREDATORS):
            reward = reward - DISTANCE_WEIGHT * dist[i]
            reward = reward + bonus[i]
        info = {"cycle": self.cycle, "done": self.cycle >= self.episode_steps, "captures": caught.sum(dim=0)}
        return self.observations(), reward, info

    def observations(self) -> torch.Tensor:
        """(N, 3, 12) float32: [own vel, own pos, relative positions of the 3 other agents, prey vel]."""
        own = self._p[:, :NUM_PREDATORS]  # (2, 3, N)
        rel = (self._p[:, self._others] - own[:, :, None]).permute(1, 2, 0, 3)  # (3, 3 others, 2, N)
        prey_vel = self._v[:, PREY:PREY + 1].expand(2, NUM_PREDATORS, self.n_envs)
        obs = torch.cat([self._v[:, :NUM_PREDATORS].transpose(0, 1), own.transpose(0, 1),
                         rel.reshape(NUM_PREDATORS, 6, self.n_envs), prey_vel.transpose(0, 1)], dim=1)  # (3, 12, N)
        return obs.permute(2, 0, 1).to(torch.float32).contiguous()

    # -- state -------------------------------------------------------------------------------------
    def world_state(self) -> torch.Tensor:
        """(N, 4, 4) float64 [px, py, vx, vy] per agent: predators 0-2, then the prey."""
        return torch.cat([self.pos, self.vel], dim=-1)

    def state_digest(self) -> str:
        """SHA-256 of every world's state: equal across processes iff the states are bit-identical."""
        return hashlib.sha256(self.world_state().cpu().contiguous().numpy().tobytes()).hexdigest()


def record_batched_episode(policy_fn: Callable[[np.ndarray], Any], path: str, seed: int, world: int = 0,
                           n_envs: int = 1, episode: int = 0, episode_steps: int = DEFAULT_EPISODE_STEPS,
                           fps: int | None = None) -> int:
    """Step `n_envs` batched worlds for one episode and render world `world` with mpe2's renderer to `path`.

    `policy_fn(obs (N, 3, 12)) -> actions (N, 3, 5)`.  The worlds start at episode index `episode` of a
    run seeded `seed` (world w is episode `episode + w`).  Each frame copies world `world`'s state into an
    mpe2 env that only draws.  Returns the number of frames (initial frame plus one per cycle).
    """
    import imageio.v2 as imageio

    from .predator_prey import RENDER_FPS, PredatorPrey

    if not 0 <= world < n_envs:
        raise ValueError(f"world must be in [0, {n_envs}), got {world}")
    fps = fps or RENDER_FPS
    env = BatchedPredatorPrey(n_envs, seed, episode_steps=episode_steps)
    canvas = PredatorPrey(seed, episode_steps=episode_steps, render_mode="rgb_array")
    try:
        canvas.reset(episode=episode + world)  # the same spawn: the camera range mpe2 would use
        obs = env.reset(episode=episode)
        frames: list[npt.ArrayLike] = []
        for _ in range(episode_steps + 1):
            canvas.set_world_state(env.world_state()[world].cpu().numpy())
            frames.append(canvas.render_frame())
            if env.cycle is not None and env.cycle >= episode_steps:
                break
            obs, _, _ = env.step(policy_fn(obs.cpu().numpy()))
    finally:
        canvas.close()
    if str(path).lower().endswith(".gif"):
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return len(frames)
