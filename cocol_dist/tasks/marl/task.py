"""`MARLTask`: the predator-prey example's flags, paper defaults, and its robots (gloo) and team (simulated)."""
from __future__ import annotations

import os
from typing import Callable, Optional

import numpy as np
import torch

from ...algorithms import ALGORITHMS
from ...errors import UsageError
from ...rl import ppo
from ...training.task import CENTRALIZED, Robot, Task
from .world import SYNC_MODES, SharedWorld, describe_env, make_env

CENTRALIZED_EPOCHS = 10          # the paper's centralized main.py


def rounds_per_iteration(algorithm: str, epochs: int) -> int:
    """Communication rounds per rollout: 1 where the epochs are local steps, else one per epoch."""
    return 1 if _epochs_are_local_steps(algorithm) else epochs


def _epochs_are_local_steps(algorithm: str) -> bool:
    return algorithm == CENTRALIZED or "local_steps" in ALGORITHMS[algorithm].hyperparameters


class ActorCritic(torch.nn.Module):
    """One robot's two networks, so the runner saves, averages and checks them as one model."""

    def __init__(self):
        super().__init__()
        self.actor, self.critic = ppo.Actor(), ppo.Critic()

    def forward(self, batch: ppo.Batch) -> torch.Tensor:
        """This robot's PPO loss on its batch (the simulated team calls it once per robot)."""
        return ppo.ppo_loss(self.actor, self.critic, batch)


class MARLTask(Task):
    """Predator-prey with decentralized PPO: three predator robots, one process each, learn to catch a
    heuristic prey (paper §V-C). torchrun --nproc_per_node 3 examples/marl.py --algorithm cocol --seed 0;
    centralized: python examples/marl.py --algorithm centralized."""
    name = "marl"
    metrics = ("reward",)
    default_rounds = None            # from --iterations
    default_eval_every = None        # one evaluation per iteration (--log-every)
    default_topology = "complete"    # the paper's nx.wheel_graph(3) is the triangle K3

    def add_arguments(self, g):
        g.add_argument("--iterations", type=int, default=400,
                       help="PPO iterations (rollouts); the paper: about 3572 (10M of its timesteps)")
        g.add_argument("--episodes", type=int, default=ppo.EPISODES_PER_ITERATION, help="episodes per rollout")
        g.add_argument("--episode-steps", type=int, default=50, help="env cycles per episode (the paper: 50)")
        g.add_argument("--epochs", type=int, default=None,
                       help="PPO epochs per rollout for dsgt/allreduce (default 5); for cocol, dinno, kgt, dsgd "
                            "and centralized the epochs are --local-steps")
        g.add_argument("--critic-lr", type=float, default=None,
                       help="critic step size (default: the algorithm's; DSGT-PPO: 1e-5)")
        g.add_argument("--envs", type=int, default=0,
                       help="batched worlds per process (cocol_dist.envs.batched_predator_prey, a tensor port of the "
                            "mpe2 dynamics): each rollout's --episodes run N at a time (a multiple of N). "
                            "0: step one mpe2 world at a time. The paper's batch: --envs 14 (14 episodes per rollout)")
        g.add_argument("--world-sync", default="policies", choices=SYNC_MODES,
                       help="keep the world copies identical by sharing the actors once per rollout (fast), or "
                            "by exchanging actions every step (for machines whose floating point may differ)")
        g.add_argument("--log-every", type=int, default=1, help="evaluate (log a row) every this many iterations")
        g.add_argument("--watch", default=None, metavar="RUN_DIR",
                       help="no training: render one episode of RUN_DIR's saved policies to --video")
        g.add_argument("--video", default=None, help="--watch output file (.gif)")

    def algorithm_defaults(self, algorithm):
        # experiment-spec §5.3-5.5: Adam 3e-4 (centralized, DiNNO, CoCoL), constant; DiNNO ρ = 1 constant;
        # DSGT-PPO α_actor = 1e-2, α_critic = 1e-5; CoCoL T = 5, μ = 1e-3 (the paper's text for the tasks after
        # MNIST). K-GT's γ is in neither paper nor code (no K-GT-PPO existed): chosen here.
        return {
            "cocol": {"lr": 3e-4, "local_steps": ppo.EPOCHS, "mu": 1e-3, "inner": "adam"},
            "dinno": {"lr": 3e-4, "local_steps": ppo.EPOCHS, "rho": 1.0, "rho_scaling": 1.0, "inner": "adam"},
            "dsgt": {"lr": 1e-2},
            "kgt": {"lr": 1e-2, "local_steps": ppo.EPOCHS, "outer_lr": 1.0},
            "dsgd": {"lr": 1e-3, "local_steps": ppo.EPOCHS, "inner": "sgd"},
            "allreduce": {"lr": 3e-4, "inner": "adam"},
            CENTRALIZED: {"lr": 3e-4, "local_steps": CENTRALIZED_EPOCHS, "inner": "adam"},
        }[algorithm]

    def critic_lr(self, algorithm: str, lr: float, given: Optional[float]) -> float:
        if given is not None:
            return given
        return 1e-5 if algorithm == "dsgt" else lr

    def epochs(self, args) -> int:
        alg = args.algorithm
        if _epochs_are_local_steps(alg):
            if args.epochs is not None:
                raise UsageError(f"--epochs does not apply to {alg}: its PPO epochs are --local-steps")
            return args.local_steps or self.algorithm_defaults(alg)["local_steps"]
        return args.epochs or ppo.EPOCHS

    def instead_of_training(self, args):
        """--watch RUN_DIR: render one episode of that run's saved policies; returns the video's path."""
        if not args.watch:
            return None
        from .watch import watch  # watch.py loads this module's ActorCritic
        return watch(args.watch, args.video or os.path.join(args.watch, "episode.gif"), seed=args.seed,
                     episode_steps=args.episode_steps, envs=args.envs)

    def configure(self, args):
        if args.backend != "gloo":
            from ...envs.predator_prey import NUM_PREDATORS
            if args.robots not in (None, NUM_PREDATORS):
                raise UsageError(f"predator-prey has {NUM_PREDATORS} predators: --backend sim needs --robots "
                                 f"{NUM_PREDATORS}, got {args.robots}")
            args.robots = NUM_PREDATORS
            if args.sim_batching != "loop":
                raise UsageError("the MARL team evaluates its robots' PPO losses one after another "
                                 "(--sim-batching loop)")
        if args.rounds is not None:
            raise UsageError("the MARL example counts --iterations (rollouts), not --rounds")
        if min(args.iterations, args.episodes, args.episode_steps, args.log_every) < 1 or (args.epochs or 1) < 1:
            raise UsageError("--iterations, --episodes, --episode-steps, --epochs and --log-every must be >= 1")
        if args.envs < 0 or (args.envs and args.episodes % args.envs):
            raise UsageError(f"--episodes ({args.episodes}) must be a multiple of --envs ({args.envs}), "
                             "and --envs >= 0")
        args.epochs = self.epochs(args)  # resolved once; the run's config records it
        per = rounds_per_iteration(args.algorithm, args.epochs)
        args.rounds = args.iterations * per
        if args.eval_every is None:
            args.eval_every = args.log_every * per

    def robot(self, cfg, rank, n):
        from ...envs.predator_prey import NUM_PREDATORS
        centralized = cfg["algorithm"] == CENTRALIZED
        if not centralized and n != NUM_PREDATORS:
            raise UsageError(f"predator-prey has {NUM_PREDATORS} predators: start "
                             f"{NUM_PREDATORS} processes (torchrun --nproc_per_node {NUM_PREDATORS}), got {n}")
        from ...optimizer import default_network
        model = ActorCritic()
        world = SharedWorld(make_env(cfg), model.actor, rank, NUM_PREDATORS, cfg["seed"],
                            network=None if centralized else default_network(), sync=cfg["world_sync"])
        lr = cfg["optimizer"]["lr"]
        groups = [{"params": list(model.actor.parameters()), "lr": lr},
                  {"params": list(model.critic.parameters()),
                   "lr": self.critic_lr(cfg["algorithm"], lr, cfg["critic_lr"])}]
        # the first rollout, with θ⁰ (it also gives CoCoL's and DSGT's y⁰ = g⁰)
        rollouts = Rollouts(world, cfg, lambda r: r.pooled_batch(model.critic) if centralized
                            else r.predator_batch(rank, model.critic))
        return Robot(model=model, next_loss=lambda: ppo.ppo_loss(model.actor, model.critic, rollouts.batch),
                     evaluate=lambda: {"reward": rollouts.reward()}, describe=describe_run(cfg, model),
                     end_round=rollouts.end_round, log_fields=rollouts.log_fields, param_groups=groups,
                     state=rollouts.state, load_state=rollouts.load_state)

    def team(self, cfg, n, vectorize=False):
        """The simulated backend: the three predators in one process, one shared world (no world exchange),
        the same algorithms and byte accounting through the simulated network. Each robot acts with its
        own actor and its own noise generator, as the gloo robots do."""
        from ...team import StackedModel
        template = ActorCritic()
        model = StackedModel(template, n)
        actors, critics = [ppo.Actor() for _ in range(n)], [ppo.Critic() for _ in range(n)]
        world = SharedWorld(make_env(cfg), template.actor, 0, n, cfg["seed"], team=actors)
        lr = cfg["optimizer"]["lr"]
        names = [name for name, _ in template.named_parameters()]
        stacked = dict(zip(names, model.stacked))
        groups = [{"params": [p for k, p in stacked.items() if k.startswith("actor.")], "lr": lr},
                  {"params": [p for k, p in stacked.items() if k.startswith("critic.")],
                   "lr": self.critic_lr(cfg["algorithm"], lr, cfg["critic_lr"])}]

        def sync_modules():  # the robots act and estimate values with their current weights
            for i in range(n):
                weights = model.robot_state_dict(i)
                actors[i].load_state_dict({k[len("actor."):]: v for k, v in weights.items() if k.startswith("actor.")})
                critics[i].load_state_dict({k[len("critic."):]: v for k, v in weights.items()
                                            if k.startswith("critic.")})

        rollouts = Rollouts(world, cfg, lambda r: [r.predator_batch(i, critics[i]) for i in range(n)],
                            before_collect=sync_modules)
        return Robot(model=model, next_loss=lambda: model(rollouts.batch).sum(),  # robot i's PPO loss, summed
                     evaluate=lambda: [{"reward": rollouts.reward()}] * n,
                     describe=describe_run(cfg, template, "; simulated network, one shared world"),
                     save=lambda i: model.robot_state_dict(i), end_round=rollouts.end_round,
                     log_fields=rollouts.log_fields, param_groups=groups, state=rollouts.state,
                     load_state=rollouts.load_state)


class Rollouts:
    """The rollout a robot (or a simulated team) trains on: the first collected at once, the next after
    the last round of each iteration (so the evaluation that follows sees the updated policy), with the
    counts the log reports and the state a checkpoint keeps."""

    def __init__(self, world: SharedWorld, cfg: dict, make_batch: Callable, before_collect: Optional[Callable] = None):
        self.world, self.episodes = world, cfg["episodes"]
        self.make_batch, self.before_collect = make_batch, before_collect
        self.rounds_per_iteration = rounds_per_iteration(cfg["algorithm"], cfg["epochs"])
        self.env_steps = 0
        self.collect()

    def collect(self) -> None:
        if self.before_collect is not None:
            self.before_collect()
        rollout = self.world.collect(self.episodes)
        self.env_steps += rollout.env_steps
        self.returns = rollout.episode_returns
        self.batch = self.make_batch(rollout)

    def end_round(self, k: int) -> None:
        if (k + 1) % self.rounds_per_iteration == 0:
            self.collect()

    def reward(self) -> float:
        """The mean over the rollout's episodes of the predators' summed reward (the paper's avg_ep_rews)."""
        return float(np.mean(self.returns))

    def log_fields(self) -> dict:
        return {"iteration": self.world.iteration, "env_steps": self.env_steps,
                "paper_timesteps": self.env_steps * ppo.AEC_STEPS_PER_CYCLE,
                "environment_bytes": self.world.environment_bytes()}

    def state(self) -> dict:
        return {"world": self.world.state(), "episode_index": self.world.env.episode_index,
                "env_steps": self.env_steps, "batch": self.batch, "returns": self.returns}

    def load_state(self, state: dict) -> None:
        self.world.load_state(state["world"])
        self.world.env.episode_index = state["episode_index"]
        self.env_steps, self.batch, self.returns = state["env_steps"], state["batch"], state["returns"]


def describe_run(cfg: dict, model: ActorCritic, note: str = "") -> dict:
    """The data facts config.json records for a MARL run."""
    return {"source": describe_env(cfg) + note, "episodes": cfg["episodes"], "envs": cfg["envs"],
            "episode_steps": cfg["episode_steps"],
            "rounds_per_iteration": rounds_per_iteration(cfg["algorithm"], cfg["epochs"]), "epochs": cfg["epochs"],
            "actor_parameters": ppo.num_params(model.actor), "critic_parameters": ppo.num_params(model.critic)}
