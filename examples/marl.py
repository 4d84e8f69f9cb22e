"""Predator-prey with decentralized PPO: three predator robots, one process each, learn to catch a faster
heuristic prey in mpe2's simple_tag (the paper's §V-C).

    torchrun --nproc_per_node 3 examples/marl.py --algorithm cocol --seed 0
    python examples/marl.py --algorithm centralized --seed 0          # one policy on the pooled experience
    # 14 batched tensor worlds per process (a rollout's 14 episodes at once), about 20x faster rollouts:
    torchrun --nproc_per_node 3 examples/marl.py --algorithm cocol --envs 14
    python examples/marl.py --algorithm cocol --envs 14 --backend sim  # the three predators in one process
    python examples/marl.py --watch RUN_DIR --video episode.gif       # render a saved run's policies
    python examples/marl.py --help

Logs reward (the mean episodic reward of the predator team) against env_steps and bytes in the common
JSONL format; `cocol-dist report RUN...` plots reward vs environment steps with a band over seeds.
"""
from cocol_dist.runner import main
from cocol_dist.tasks.marl import MARLTask

if __name__ == "__main__":
    main(MARLTask())
