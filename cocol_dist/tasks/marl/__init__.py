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
from .task import CENTRALIZED_EPOCHS, ActorCritic, MARLTask, rounds_per_iteration
from .watch import load_actors, watch
from .world import ENVIRONMENT_CHANNEL, SYNC_MODES, SharedWorld, describe_env, make_env

__all__ = ["ActorCritic", "CENTRALIZED_EPOCHS", "ENVIRONMENT_CHANNEL", "MARLTask", "SYNC_MODES", "SharedWorld",
           "describe_env", "load_actors", "make_env", "rounds_per_iteration", "watch"]
