"""Datasets for the experiments (MNIST: :mod:`cocol_dist.data.mnist`)."""
