"""Decentralized multi-agent RL: predator-prey with decentralized PPO (paper §V-C, experiment-spec §5).

Three predator robots, one process each, learn to catch a faster heuristic prey in mpe2's
`simple_tag` (wrapped in `cocol_dist.envs.predator_prey`). Each robot has its own actor and critic;
its PPO updates go through the decentralized optimizer, with the actor and the critic as two
parameter groups of one `DecentralizedOptimizer` (each group its own learning rate). Every update
is elementwise in the parameters or a weighted sum over neighbours, so two groups of one optimizer
compute exactly what two optimizers would, while the robot sends one flat message a round instead
of two.

One shared world. Every process steps an identical, identically seeded copy of the environment, and
every robot acts with its own policy. The copies are kept identical through `network.exchange` over
the complete graph, purpose "environment" (counted apart from learning traffic, which alone enters
the `bytes` figures): by default the robots share their actors once per rollout and each process
evaluates all three policies with per-robot noise generators seeded alike everywhere; with
--world-sync actions they exchange their sampled actions at every step instead (see SharedWorld).
Each message carries a checksum of the sender's world state, so a copy that drifts (another seed,
another library version) stops the run with an error naming the robot.

Batched worlds (--envs N). Instead of one mpe2 world, every process steps N worlds of
`cocol_dist.envs.batched_predator_prey` (a tensor port of the same mpe2 dynamics, tested against it)
and runs each rollout's episodes N at a time; world w of a batch is the episode mpe2 would have spawned
at that index. Both world-sync modes and the checksum work as for one world (the actions message holds
N actions per robot); --watch --envs N renders world 0 of N batched worlds.

Simulated backend (--backend sim): the three predators in one process, one shared world and no world
exchange, the same algorithms and byte accounting through the simulated network; robot j acts with its
own actor and noise generator j as on gloo, so a sim run repeats the three-process run.

Iterations and rounds. One iteration = one rollout (14 episodes of 50 env cycles) followed by the
PPO epochs on it. How the epochs map onto rounds depends on the algorithm:
- cocol, dinno, kgt, dsgd: the epochs are the algorithm's T local steps, one communication round per
  rollout (experiment-spec §5.4-5.5). CoCoL: T = 5 local Adam steps on the PPO loss plus
  ⟨θ, y − g⟩ + μ/2‖θ − θᵏ‖²; the tracking gradient gᵏ⁺¹ is the first gradient of the next round, at
  θᵏ⁺¹ on the *new* rollout's batch (tracking_gradient "reuse"); y⁰ = g⁰ come from the first rollout.
- dsgt (and allreduce): no local steps, so each epoch is one round: 5 rounds per rollout, all on the
  same batch, as the paper's DSGT-PPO.
- centralized: one process, one actor and critic acting for all three predators and trained on the
  pooled transitions, 10 epochs (its local steps), one round per rollout.
The rollout for the next iteration is collected right after the last round of the current one, so
the evaluation that follows reports the updated policy.

Logged per evaluation (one per iteration by default): reward = the mean over the iteration's 14
episodes of the episode's summed reward of all three predators (the paper's avg_ep_rews),
env_steps (env cycles so far; the paper's "timesteps" count 4 per cycle, logged as
paper_timesteps) and environment_bytes.
"""
from __future__ import annotations

import os
from typing import Optional

import numpy as np
import torch

from .. import topology as topo
from ..algorithms import ALGORITHMS
from ..network import ENVIRONMENT, CommunicationError
from ..rl import ppo
from ..rounds import RoundPlanner
from ..errors import UsageError
from ..training.task import CENTRALIZED, Robot, Task

ENVIRONMENT_CHANNEL = 3_000_000   # message channel of the action exchange (apart from optimizers')
CENTRALIZED_EPOCHS = 10          # the paper's centralized main.py
SYNC_MODES = ("policies", "actions")


def rounds_per_iteration(algorithm: str, epochs: int) -> int:
    """Communication rounds per rollout: 1 where the epochs are local steps, else one per epoch."""
    return 1 if _epochs_are_local_steps(algorithm) else epochs


def _epochs_are_local_steps(algorithm: str) -> bool:
    return algorithm == CENTRALIZED or "local_steps" in ALGORITHMS[algorithm].hyperparameters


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
        return watch(args.watch, args.video or os.path.join(args.watch, "episode.gif"), seed=args.seed,
                     episode_steps=args.episode_steps, envs=args.envs)

    def configure(self, args):
        if args.backend != "gloo":
            from ..envs.predator_prey import NUM_PREDATORS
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
        from ..envs.predator_prey import NUM_PREDATORS
        centralized = cfg["algorithm"] == CENTRALIZED
        if not centralized and n != NUM_PREDATORS:
            raise UsageError(f"predator-prey has {NUM_PREDATORS} predators: start "
                             f"{NUM_PREDATORS} processes (torchrun --nproc_per_node {NUM_PREDATORS}), got {n}")
        from ..optimizer import default_network
        model = ActorCritic()
        env = make_env(cfg)
        world = SharedWorld(env, model.actor, rank, NUM_PREDATORS, cfg["seed"],
                            network=None if centralized else default_network(), sync=cfg["world_sync"])
        per = rounds_per_iteration(cfg["algorithm"], cfg["epochs"])
        lr = cfg["optimizer"]["lr"]
        groups = [{"params": list(model.actor.parameters()), "lr": lr},
                  {"params": list(model.critic.parameters()),
                   "lr": self.critic_lr(cfg["algorithm"], lr, cfg["critic_lr"])}]
        state = {"env_steps": 0}

        def new_rollout():
            rollout = world.collect(cfg["episodes"])
            state["env_steps"] += rollout.env_steps
            state["returns"] = rollout.episode_returns
            state["batch"] = (rollout.pooled_batch(model.critic) if centralized
                              else rollout.predator_batch(rank, model.critic))

        new_rollout()  # the first rollout, with θ⁰ (it also gives CoCoL's and DSGT's y⁰ = g⁰)

        def end_round(k):
            if (k + 1) % per == 0:
                new_rollout()

        def next_loss():
            return ppo.ppo_loss(model.actor, model.critic, state["batch"])

        def log_fields():
            return {"iteration": world.iteration, "env_steps": state["env_steps"],
                    "paper_timesteps": state["env_steps"] * ppo.AEC_STEPS_PER_CYCLE,
                    "environment_bytes": world.environment_bytes()}

        def save_state():
            return {"world": world.state(), "episode_index": env.episode_index, "env_steps": state["env_steps"],
                    "batch": state["batch"], "returns": state["returns"]}

        def load_state(s):
            world.load_state(s["world"])
            env.episode_index = s["episode_index"]
            state.update(env_steps=s["env_steps"], batch=s["batch"], returns=s["returns"])

        describe = {"source": describe_env(cfg), "episodes": cfg["episodes"], "envs": cfg["envs"],
                    "episode_steps": cfg["episode_steps"], "rounds_per_iteration": per,
                    "epochs": cfg["epochs"], "actor_parameters": ppo.num_params(model.actor),
                    "critic_parameters": ppo.num_params(model.critic)}
        return Robot(model=model, next_loss=next_loss, evaluate=lambda: {"reward": float(np.mean(state["returns"]))},
                     describe=describe, end_round=end_round, log_fields=log_fields, param_groups=groups,
                     state=save_state, load_state=load_state)


    def team(self, cfg, n, vectorize=False):
        """The simulated backend: the three predators in one process, one shared world (no world exchange),
        the same algorithms and byte accounting through the simulated network. Each robot acts with its
        own actor and its own noise generator, as the gloo robots do."""
        from ..team import StackedModel
        template = ActorCritic()
        model = StackedModel(template, n)
        env = make_env(cfg)
        actors, critics = [ppo.Actor() for _ in range(n)], [ppo.Critic() for _ in range(n)]
        world = SharedWorld(env, template.actor, 0, n, cfg["seed"], team=actors)
        per = rounds_per_iteration(cfg["algorithm"], cfg["epochs"])
        lr = cfg["optimizer"]["lr"]
        names = [name for name, _ in template.named_parameters()]
        stacked = dict(zip(names, model.stacked))
        groups = [{"params": [p for k, p in stacked.items() if k.startswith("actor.")], "lr": lr},
                  {"params": [p for k, p in stacked.items() if k.startswith("critic.")],
                   "lr": self.critic_lr(cfg["algorithm"], lr, cfg["critic_lr"])}]
        state = {"env_steps": 0}

        def sync_modules():
            for i in range(n):
                weights = model.robot_state_dict(i)
                actors[i].load_state_dict({k[len("actor."):]: v for k, v in weights.items() if k.startswith("actor.")})
                critics[i].load_state_dict({k[len("critic."):]: v for k, v in weights.items()
                                            if k.startswith("critic.")})

        def new_rollout():
            sync_modules()
            rollout = world.collect(cfg["episodes"])
            state["env_steps"] += rollout.env_steps
            state["returns"] = rollout.episode_returns
            state["batches"] = [rollout.predator_batch(i, critics[i]) for i in range(n)]

        new_rollout()

        def end_round(k):
            if (k + 1) % per == 0:
                new_rollout()

        def next_loss():
            return model(state["batches"]).sum()  # robot i's PPO loss on its own batch, summed

        def log_fields():
            return {"iteration": world.iteration, "env_steps": state["env_steps"],
                    "paper_timesteps": state["env_steps"] * ppo.AEC_STEPS_PER_CYCLE, "environment_bytes": 0}

        def save_state():
            return {"world": world.state(), "episode_index": env.episode_index, "env_steps": state["env_steps"],
                    "batches": state["batches"], "returns": state["returns"]}

        def load_state(s):
            world.load_state(s["world"])
            env.episode_index = s["episode_index"]
            state.update(env_steps=s["env_steps"], batches=s["batches"], returns=s["returns"])

        describe = {"source": describe_env(cfg) + "; simulated network, one shared world", "episodes": cfg["episodes"],
                    "envs": cfg["envs"], "episode_steps": cfg["episode_steps"], "rounds_per_iteration": per,
                    "epochs": cfg["epochs"], "actor_parameters": ppo.num_params(template.actor),
                    "critic_parameters": ppo.num_params(template.critic)}
        return Robot(model=model, next_loss=next_loss,
                     evaluate=lambda: [{"reward": float(np.mean(state["returns"]))}] * n, describe=describe,
                     save=lambda i: model.robot_state_dict(i), end_round=end_round, log_fields=log_fields,
                     param_groups=groups, state=save_state, load_state=load_state)


def make_env(cfg: dict):
    """This process's world(s): `cfg["envs"]` batched tensor worlds, or one mpe2 world (envs 0)."""
    if cfg.get("envs"):
        from ..envs.batched_predator_prey import BatchedPredatorPrey
        return BatchedPredatorPrey(cfg["envs"], seed=cfg["seed"], episode_steps=cfg["episode_steps"])
    from ..envs.predator_prey import PredatorPrey
    return PredatorPrey(seed=cfg["seed"], episode_steps=cfg["episode_steps"])


def describe_env(cfg: dict) -> str:
    if cfg.get("envs"):
        return (f"batched predator-prey (port of mpe2 simple_tag, paper scenario), {cfg['envs']} worlds, "
                f"seed {cfg['seed']}")
    return f"mpe2 simple_tag (paper scenario), seed {cfg['seed']}"


def load_actors(run_dir: str):
    """The saved actors of a run: one per predator (centralized: its one actor for all three)."""
    from ..envs.predator_prey import NUM_PREDATORS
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
        from ..envs.batched_predator_prey import record_batched_episode
        frames = record_batched_episode(policy, video, seed=seed, world=world, n_envs=envs,
                                        episode_steps=episode_steps)
    else:
        from ..envs.predator_prey import record_episode
        frames = record_episode(policy, video, seed=seed, episode_steps=episode_steps)
    print(f"[marl] wrote {video} ({frames} frames) from {run_dir}", flush=True)
    return video
