"""Reinforcement-learning pieces (PPO) for the paper's multi-agent predator-prey experiment."""
