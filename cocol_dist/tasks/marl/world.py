"""The predator-prey world every robot steps: its own identical copy (`SharedWorld`), kept identical by
exchanging policies or actions with a checksum, and the environments it can be (`make_env`)."""
from __future__ import annotations

import numpy as np
import torch

from ... import topology as topo
from ...network import ENVIRONMENT, CommunicationError
from ...rl import ppo
from ...rounds import RoundPlanner

ENVIRONMENT_CHANNEL = 3_000_000   # message channel of the action exchange (apart from optimizers')
SYNC_MODES = ("policies", "actions")


class SharedWorld:
    """This robot's copy of the world and the exchange that keeps every copy identical.

    sync="policies" (default): at the start of each iteration the robots exchange their actors'
    parameters (one message per neighbour per rollout); every process then evaluates every robot's
    policy itself, drawing robot j's exploration noise from generator j, seeded alike everywhere, so
    all processes compute the same actions bit for bit without talking during the rollout.
    sync="actions": the robots exchange their sampled actions at every env step (700 small messages per
    rollout): slower in lock step, but it needs no bit-identical floating point across machines.
    Either way the message carries a checksum of the sender's world, compared on receipt."""

    def __init__(self, env, actor: ppo.Actor, rank: int, n: int, seed: int, network=None, sync: str = "policies",
                 team=None):
        if sync not in SYNC_MODES:
            raise ValueError(f"sync must be one of {SYNC_MODES}, got {sync!r}")
        self.env, self.actor, self.rank, self.n, self.sync = env, actor, rank, n, sync
        self.generators = [torch.Generator().manual_seed(seed * 1000 + j + 1) for j in range(n)]
        self.iteration = 0
        self.network = network
        self.batched = hasattr(env, "n_envs")  # a BatchedPredatorPrey: N worlds per step
        # team without a network: every robot's actor in this process (the simulated backend)
        self.team = list(team) if team is not None else None
        if network is not None:
            self.counter = network.new_counter()
            self.planner = RoundPlanner(topo.complete(n), n, rank)
            if sync == "policies":
                self.team = [actor if j == rank else ppo.Actor() for j in range(n)]

    def fingerprint(self) -> float:
        if self.env.cycle is None:  # no episode started yet: the library's initial state is arbitrary
            return 0.0
        return float(np.float32(float(self.env.world_state().sum())))

    def _exchange(self, vector: torch.Tensor):
        """Send this robot's vector plus its world checksum to every other robot; their vectors by rank."""
        mine = torch.cat([vector.detach().float().reshape(-1), torch.tensor([self.fingerprint()])])
        inbox = self.network.exchange([mine], self.planner.plan(self.iteration), self.counter, ENVIRONMENT,
                                      ENVIRONMENT_CHANNEL)
        for j, (received,) in inbox.received.items():
            if float(received[-1]) != float(mine[-1]):
                raise CommunicationError(
                    f"rank {self.rank}, iteration {self.iteration}, env cycle {self.env.cycle}: robot {j}'s copy "
                    "of the world differs from this one (checksum of positions and velocities); every robot "
                    "must build the environment with the same --seed and library versions")
        return {j: received[:-1] for j, (received,) in inbox.received.items()}

    def _share_policies(self) -> None:
        theirs = self._exchange(torch.nn.utils.parameters_to_vector(self.actor.parameters()))
        assert self.team is not None  # sync="policies" keeps a copy of every robot's actor
        with torch.no_grad():
            for j, vector in theirs.items():
                torch.nn.utils.vector_to_parameters(vector, self.team[j].parameters())

    def choose_actions(self, obs):
        """Actions (3, 5) for obs (3, 12), or (N, 3, 5) for N batched worlds' obs (N, 3, 12)."""
        if self.network is None and self.team is None:  # one actor plays every predator (centralized)
            action, logp = self.actor.act(obs, self.generators[0])
            return action.numpy(), logp.numpy()
        if self.team is not None:  # every robot's policy evaluated here, robot j's noise from generator j
            pairs = [self.team[j].act(obs[..., j, :], self.generators[j]) for j in range(self.n)]
            return (torch.stack([a for a, _ in pairs], dim=-2).numpy(),
                    torch.stack([lp for _, lp in pairs], dim=-1).numpy())
        action, logp = self.actor.act(obs[..., self.rank, :], self.generators[self.rank])
        actions = np.zeros(tuple(obs.shape[:-2]) + (self.n, ppo.ACT_DIM), dtype=np.float32)
        log_probs = np.zeros(tuple(obs.shape[:-2]) + (self.n,), dtype=np.float32)  # only this robot's is used
        actions[..., self.rank, :], log_probs[..., self.rank] = action.numpy(), logp.numpy()
        for j, vector in self._exchange(action).items():
            actions[..., j, :] = vector.numpy().reshape(action.shape)
        return actions, log_probs

    def collect(self, episodes: int) -> ppo.Rollout:
        if self.team is not None and self.network is not None:
            self._share_policies()
        rollout = (ppo.collect_batched if self.batched else ppo.collect)(self.env, self.choose_actions, episodes)
        self.iteration += 1
        return rollout

    def environment_bytes(self) -> int:
        """Bytes all robots sent for the shared world (each sends the same on the complete graph)."""
        return 0 if self.network is None else self.counter.summary(ENVIRONMENT)["bytes_sent"] * self.n

    def state(self) -> dict:
        return {"generators": [g.get_state() for g in self.generators], "iteration": self.iteration,
                "counter": None if self.network is None else self.counter.state_dict()}

    def load_state(self, state: dict) -> None:
        for g, s in zip(self.generators, state["generators"]):
            g.set_state(s)
        self.iteration = state["iteration"]
        if self.network is not None:
            self.counter.load_state_dict(state["counter"])


def make_env(cfg: dict):
    """This process's world(s): `cfg["envs"]` batched tensor worlds, or one mpe2 world (envs 0)."""
    if cfg.get("envs"):
        from ...envs.batched_predator_prey import BatchedPredatorPrey
        return BatchedPredatorPrey(cfg["envs"], seed=cfg["seed"], episode_steps=cfg["episode_steps"])
    from ...envs.predator_prey import PredatorPrey
    return PredatorPrey(seed=cfg["seed"], episode_steps=cfg["episode_steps"])


def describe_env(cfg: dict) -> str:
    if cfg.get("envs"):
        return (f"batched predator-prey (port of mpe2 simple_tag, paper scenario), {cfg['envs']} worlds, "
                f"seed {cfg['seed']}")
    return f"mpe2 simple_tag (paper scenario), seed {cfg['seed']}"
