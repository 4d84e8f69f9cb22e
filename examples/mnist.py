"""Collaborative MNIST: ten robots, one digit class each, on a ring (the paper's Fig. 2 setting).

    torchrun --nproc_per_node 10 examples/mnist.py --algorithm cocol
    python examples/mnist.py --algorithm centralized          # the pooled-data reference
    python examples/mnist.py --help                           # every flag, with its default

Writes the run directory (config.json, log.jsonl, models/); `cocol-dist report RUN...` plots runs.
Bad flags end every robot with one line (from rank 0) and exit code 2.
"""
from cocol_dist.runner import main
from cocol_dist.tasks.mnist import MNISTTask

if __name__ == "__main__":
    main(MNISTTask())
