"""The paper's predator-prey task (experiment-spec §5.1) as a thin wrapper over mpe2's simple_tag.

Physics (integration, damping, soft contacts), collision tests, action clipping, seeding and the
renderer are mpe2's own.  The scenario is subclassed only where the paper changed it:

* 8 fixed landmarks (radius 0.2, collidable, immovable) re-placed at `LANDMARK_POSITIONS` after
  every reset (mpe2 draws them at random);
* predator observation without landmarks: 12-d [own vel (2), own pos (2), relative positions of
  the 3 other agents (6), prey velocity (2)]; the prey's is 10-d (mpe2's minus landmarks);
* shared predator reward, identical for all three: -0.1 * sum_adv |adv - prey| + 10 * (number of
  adversary-prey collisions).  mpe2's default adversary reward is only the +10 per collision
  term (its distance shaping is hard-disabled with ``shape = False``), so the distance term is
  added here;
* the prey is the paper's heuristic (`heuristic_prey_action`), not a learner.

Agent spawn (uniform in [-1, 1]^2, zero velocity), sizes, accelerations, max speeds and the physics
constants already equal the paper's in mpe2; they are set again explicitly so that a change of
library defaults cannot silently change the task.

Action convention: this module uses the paper's slot order (no-op, +x, -x, +y, -y), i.e. force =
accel * (a1 - a2, a3 - a4) as in PettingZoo 1.10.  mpe2 flipped the continuous slots to
(no-op, -x, +x, -y, +y) to match its discrete actions, so actions are permuted before they reach
the library.
"""

from __future__ import annotations

import hashlib
import os
from typing import Any, Callable

# The renderer draws on an off-screen pygame surface; a dummy video driver keeps any accidental
# display call from needing an X server.  Must be set before pygame is imported (via mpe2).
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")

import numpy as np  # noqa: E402
import numpy.typing as npt  # noqa: E402
from mpe2._mpe_utils.simple_env import SimpleEnv, make_env  # noqa: E402
from mpe2.simple_tag.simple_tag import Scenario as _TagScenario  # noqa: E402
from pettingzoo.utils.conversions import parallel_wrapper_fn  # noqa: E402

NUM_PREDATORS = 3
NUM_PREY = 1
OBS_DIM = 12
PREY_OBS_DIM = 10
ACT_DIM = 5
DEFAULT_EPISODE_STEPS = 50  # the paper cuts episodes after 200 AEC steps = 50 env cycles
RENDER_FPS = 10  # 1 / dt: real time

LANDMARK_POSITIONS = (
    (-1.2, -0.6), (0.1, -1.1), (-0.3, 0.4), (0.9, 0.75),
    (-0.9, 1.2), (-0.1, 1.3), (-1.2, 0.0), (1.3, 0.0),
)
LANDMARK_SIZE = 0.2
SPAWN_RANGE = 1.0
PREDATOR_SIZE, PREDATOR_ACCEL, PREDATOR_MAX_SPEED = 0.075, 3.0, 1.0
PREY_SIZE, PREY_ACCEL, PREY_MAX_SPEED = 0.05, 4.0, 1.3
DT, DAMPING, CONTACT_FORCE, CONTACT_MARGIN = 0.1, 0.25, 1e2, 1e-3

DISTANCE_WEIGHT = 0.1
CAPTURE_REWARD = 10.0
PREY_BOUND = 1.2

# Paper slot order (no-op, +x, -x, +y, -y) <-> mpe2 order (no-op, -x, +x, -y, +y): a swap of
# each +/- pair, so the permutation is its own inverse.
NOOP, PLUS_X, MINUS_X, PLUS_Y, MINUS_Y = range(ACT_DIM)
_PAPER_TO_MPE2 = np.array([NOOP, MINUS_X, PLUS_X, MINUS_Y, PLUS_Y])

ACTION_LOW, ACTION_HIGH = 0.0, 1.0


def heuristic_prey_action(prey_pos, predator_positions, bound: float = PREY_BOUND) -> np.ndarray:
    """The paper's scripted prey: flee straight away from the nearest predator.

    The direction -(nearest - prey) is scaled so that its largest component is 1, then split into
    the (no-op, +x, -x, +y, -y) slots.  Beyond |x| or |y| >= `bound` the slot that would push the
    prey further out is zeroed, which keeps it near the arena.  Returns a (5,) float array in
    [0, 1]; all zeros if the prey sits exactly on a predator (no direction to flee).
    """
    prey = np.asarray(prey_pos, dtype=np.float64)
    preds = np.asarray(predator_positions, dtype=np.float64).reshape(-1, prey.shape[0])
    nearest = preds[np.argmin(np.linalg.norm(preds - prey, axis=1))]
    away = prey - nearest
    scale = np.max(np.abs(away))
    action = np.zeros(ACT_DIM)
    if scale == 0.0:
        return action
    away = away / scale
    action[PLUS_X], action[MINUS_X] = max(away[0], 0.0), max(-away[0], 0.0)
    action[PLUS_Y], action[MINUS_Y] = max(away[1], 0.0), max(-away[1], 0.0)
    x, y = prey
    if x >= bound:
        action[PLUS_X] = 0.0
    if x <= -bound:
        action[MINUS_X] = 0.0
    if y >= bound:
        action[PLUS_Y] = 0.0
    if y <= -bound:
        action[MINUS_Y] = 0.0
    return action


def episode_seed(seed: int, episode: int) -> int:
    """Library seed for episode `episode` of a run seeded `seed` (independent streams per episode)."""
    return int(np.random.SeedSequence([seed, episode]).generate_state(1)[0])


class PaperTagScenario(_TagScenario):
    """mpe2's simple_tag scenario with the paper's landmarks, observations and shared reward."""

    def make_world(self, num_good: int = NUM_PREY, num_adversaries: int = NUM_PREDATORS,
                   num_obstacles: int = len(LANDMARK_POSITIONS)):
        world = super().make_world(num_good, num_adversaries, num_obstacles)
        world.dt, world.damping = DT, DAMPING
        world.contact_force, world.contact_margin = CONTACT_FORCE, CONTACT_MARGIN
        for agent in world.agents:
            if agent.adversary:
                agent.size, agent.accel, agent.max_speed = PREDATOR_SIZE, PREDATOR_ACCEL, PREDATOR_MAX_SPEED
            else:
                agent.size, agent.accel, agent.max_speed = PREY_SIZE, PREY_ACCEL, PREY_MAX_SPEED
        for landmark in world.landmarks:
            landmark.size, landmark.collide, landmark.movable = LANDMARK_SIZE, True, False
        return world

    def reset_world(self, world, np_random) -> None:
        """mpe2's reset (agents uniform in [-1, 1]^2, zero velocity), then fixed landmarks."""
        super().reset_world(world, np_random)
        for landmark, pos in zip(world.landmarks, LANDMARK_POSITIONS):
            landmark.state.p_pos = np.array(pos, dtype=np.float64)
            landmark.state.p_vel = np.zeros(world.dim_p)

    def adversary_reward(self, agent, world) -> float:
        """Shared by all predators: -0.1 * total predator-prey distance + 10 per capture."""
        rew = 0.0
        for prey in self.good_agents(world):
            for adv in self.adversaries(world):
                rew -= DISTANCE_WEIGHT * float(np.linalg.norm(adv.state.p_pos - prey.state.p_pos))
                if self.is_collision(prey, adv):
                    rew += CAPTURE_REWARD
        return rew

    def observation(self, agent, world) -> np.ndarray:
        """mpe2's full observation without landmark entries: [vel, pos, others' rel pos, prey vel]."""
        others = [other for other in world.agents if other is not agent]
        return np.concatenate(
            [agent.state.p_vel, agent.state.p_pos]
            + [other.state.p_pos - agent.state.p_pos for other in others]
            + [other.state.p_vel for other in others if not other.adversary]
        )


class _PaperTagEnv(SimpleEnv):
    """simple_tag's raw env (continuous actions) built around `PaperTagScenario`."""

    def __init__(self, max_cycles: int, render_mode: str | None = None) -> None:
        scenario = PaperTagScenario()
        super().__init__(scenario=scenario, world=scenario.make_world(), render_mode=render_mode,
                         max_cycles=max_cycles, continuous_actions=True)
        self.metadata["name"] = "simple_tag_paper"


# Same wrapper stack as simple_tag_v3.parallel_env: clip out-of-bounds actions, enforce the call
# order, AEC -> parallel.
paper_tag_parallel_env = parallel_wrapper_fn(make_env(_PaperTagEnv))


class PredatorPrey:
    """Three learned predators vs the heuristic prey; one `step` is one env cycle.

    Episode k after construction (or after ``reset(seed=s)``) spawns from the library seed
    ``episode_seed(seed, k)``, so copies on different processes built with the same seed and fed
    the same actions stay bit-identical (`state_digest` checks this).
    """

    def __init__(self, seed: int, episode_steps: int = DEFAULT_EPISODE_STEPS,
                 render_mode: str | None = None) -> None:
        if episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {episode_steps}")
        self.seed = int(seed)
        self.episode_steps = int(episode_steps)
        self.render_mode = render_mode
        self._env = paper_tag_parallel_env(max_cycles=self.episode_steps, render_mode=render_mode)
        self._raw = self._env.unwrapped
        self.world = self._raw.world
        self.predator_names = [a.name for a in self.world.agents if a.adversary]
        self.prey_name = next(a.name for a in self.world.agents if not a.adversary)
        self._predators = [a for a in self.world.agents if a.adversary]
        self._prey = next(a for a in self.world.agents if not a.adversary)
        self.episode_index = 0  # index of the next episode reset() starts
        self.cycle: int | None = None  # env cycles into the current episode; None before the first reset

    def reset(self, seed: int | None = None, episode: int | None = None) -> np.ndarray:
        """Start the next episode; returns the predators' observations, shape (3, 12) float32.

        ``seed`` restarts the run's seed (episode index back to 0); ``episode`` jumps to that
        episode index (e.g. to replay episode k of a run).
        """
        if seed is not None:
            self.seed, self.episode_index = int(seed), 0
        if episode is not None:
            self.episode_index = int(episode)
        obs, _ = self._env.reset(seed=episode_seed(self.seed, self.episode_index))
        self.episode_index += 1
        self.cycle = 0
        return self._stack(obs)

    def step(self, actions) -> tuple[np.ndarray, float, dict[str, Any]]:
        """One env cycle: the three predators' actions (3, 5) plus the heuristic prey.

        Actions use the paper's slots (no-op, +x, -x, +y, -y) and are clipped to [0, 1].
        Returns (obs (3, 12) float32, shared predator reward, info) where info has ``cycle``,
        ``done`` (episode finished: call `reset`), ``captures``, ``predator_rewards`` (the
        library's three per-agent rewards, equal by construction) and ``prey_reward``.
        """
        act = np.asarray(actions, dtype=np.float64)
        if act.shape != (NUM_PREDATORS, ACT_DIM):
            raise ValueError(f"actions must have shape ({NUM_PREDATORS}, {ACT_DIM}) (one row per "
                             f"predator: no-op, +x, -x, +y, -y), got {act.shape}")
        if not np.all(np.isfinite(act)):
            raise ValueError(f"actions must be finite, got {act.tolist()}")
        if self.cycle is None or self.cycle >= self.episode_steps:
            raise RuntimeError("episode over (or never started): call reset() before step()")
        # float32 like the library's Box, so its clipping wrapper never has to warn.
        act = np.clip(act, ACTION_LOW, ACTION_HIGH).astype(np.float32)
        prey_act = heuristic_prey_action(self._prey.state.p_pos, self.predator_positions())
        env_actions = {name: act[i, _PAPER_TO_MPE2] for i, name in enumerate(self.predator_names)}
        env_actions[self.prey_name] = prey_act[_PAPER_TO_MPE2].astype(np.float32)
        obs, rewards, _, _, _ = self._env.step(env_actions)
        self.cycle += 1
        scenario = self._raw.scenario
        info = {
            "cycle": self.cycle,
            "done": self.cycle >= self.episode_steps,
            "captures": sum(scenario.is_collision(self._prey, p) for p in self._predators),
            "predator_rewards": tuple(float(rewards[name]) for name in self.predator_names),
            "prey_reward": float(rewards[self.prey_name]),
        }
        return self._stack(obs), float(rewards[self.predator_names[0]]), info

    def predator_positions(self) -> np.ndarray:
        """(3, 2) predator positions (a copy)."""
        return np.array([p.state.p_pos for p in self._predators])

    def prey_position(self) -> np.ndarray:
        return np.array(self._prey.state.p_pos)

    def world_state(self) -> np.ndarray:
        """(4, 4) float64 [px, py, vx, vy] per agent: predators 0-2, then the prey."""
        return np.array([np.concatenate([a.state.p_pos, a.state.p_vel]) for a in self.world.agents])

    def set_world_state(self, state) -> None:
        """Place every agent: (4, 4) [px, py, vx, vy] rows as `world_state` returns them (landmarks stay)."""
        state = np.asarray(state, dtype=np.float64)
        if state.shape != (len(self.world.agents), 4):
            raise ValueError(f"state must have shape ({len(self.world.agents)}, 4), got {state.shape}")
        for agent, row in zip(self.world.agents, state):
            agent.state.p_pos = row[:2].copy()
            agent.state.p_vel = row[2:].copy()

    def state_digest(self) -> str:
        """SHA-256 of `world_state`'s bytes: equal across processes iff the states are bit-identical."""
        return hashlib.sha256(np.ascontiguousarray(self.world_state()).tobytes()).hexdigest()

    def render_frame(self) -> np.ndarray:
        """RGB frame (H, W, 3) uint8 from mpe2's renderer; needs ``render_mode="rgb_array"``."""
        if self.render_mode != "rgb_array":
            raise RuntimeError(f'render_frame needs render_mode="rgb_array", got {self.render_mode!r}')
        return self._env.render()

    def close(self) -> None:
        """Close the library env (note: mpe2 calls pygame.quit(), which is process-wide)."""
        self._env.close()

    def _stack(self, obs: dict[str, np.ndarray]) -> np.ndarray:
        return np.stack([obs[name] for name in self.predator_names]).astype(np.float32, copy=False)


def record_episode(policy_fn: Callable[[np.ndarray], Any], path: str, seed: int,
                   fps: int = RENDER_FPS, episode_steps: int = DEFAULT_EPISODE_STEPS,
                   episode: int = 0) -> int:
    """Render one episode with mpe2's renderer and write it to `path` (.gif; .mp4 needs imageio-ffmpeg).

    `policy_fn(obs (3, 12)) -> actions (3, 5)`.  The episode is episode index `episode` of a run
    seeded `seed`, so it is the same spawn a training env with that seed saw.  Returns the number
    of frames written (initial frame plus one per cycle).
    """
    import imageio.v2 as imageio

    env = PredatorPrey(seed, episode_steps=episode_steps, render_mode="rgb_array")
    try:
        obs = env.reset(episode=episode)
        frames: list[npt.ArrayLike] = [env.render_frame()]
        for _ in range(episode_steps):
            obs, _, _ = env.step(policy_fn(obs))
            frames.append(env.render_frame())
    finally:
        env.close()
    if str(path).lower().endswith(".gif"):
        # imageio's pillow GIF writer takes the frame duration in milliseconds; loop=0 repeats.
        imageio.mimsave(path, frames, duration=1000.0 / fps, loop=0)
    else:
        imageio.mimsave(path, frames, fps=fps)
    return len(frames)
