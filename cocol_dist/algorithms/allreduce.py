"""All-reduce: the centralized-equivalent baseline.

Every step averages the gradients of all N robots exactly, then takes one inner step:

    ḡ = (1/N) Σⱼ ∇Lⱼ(θ; batchⱼ);   θ ← inner_step(θ, ḡ)

which is centralized training on the pooled batch. The average is an all-to-all exchange over the
complete graph with weights 1/N (summed in rank order, so every rank stays bit-identical); its bytes are
counted like any other traffic: (N − 1) · d · b per rank per step (b bytes per entry) plus headers — a naive all-to-all,
where a ring all-reduce would move about 2 · d · b bytes. The `topology` argument is ignored; `weights` is refused.
"""
from __future__ import annotations

from .base import Algorithm


class AllReduce(Algorithm):
    name = "allreduce"
    hyperparameters = {}
    default_inner = "adam"
    all_to_all = True
    streams = ("grad",)

    def local_update(self, theta, grad):
        (mean_grad,) = self.ctx.exchange({"grad": grad}).mix()
        self.ctx.inner_step(mean_grad)

    def vectors_per_round(self):
        return 1
