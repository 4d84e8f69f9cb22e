"""DSGD: decentralized SGD with gossip averaging, the no-tracking control.

    T times:  xᵢ ← xᵢ − lr ∇Lᵢ(xᵢ; batch)        (local steps; T = 1 is classic DSGD)
    xᵢᵏ⁺¹ = Σⱼ wᵢⱼ xⱼ

With a constant step it converges to a neighbourhood of θ* whose size grows with the heterogeneity of
the local losses — the bias gradient tracking removes. Sent per round: xᵢ (1 vector).
"""
from __future__ import annotations

from .base import Algorithm, positive_int


class DSGD(Algorithm):
    name = "dsgd"
    hyperparameters = {"local_steps": positive_int("T, local steps between gossip rounds", 1)}
    default_inner = "sgd"
    streams = ("theta",)

    def local_update(self, theta, grad):
        self.ctx.inner_step(grad)

    def on_round_end(self, theta):
        (theta_mixed,) = self.ctx.exchange({"theta": theta}).mix()
        theta.copy_(theta_mixed)

    def vectors_per_round(self):
        return 1
