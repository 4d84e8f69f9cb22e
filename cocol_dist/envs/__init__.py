"""Environments for the paper's experiments (predator-prey on mpe2's simple_tag)."""
