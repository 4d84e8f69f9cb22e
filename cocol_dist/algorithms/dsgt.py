"""DSGT: decentralized stochastic gradient tracking, adapt-then-combine form (experiment-spec §2.3).

    xᵢᵏ⁺¹ = Σⱼ wᵢⱼ (xⱼᵏ − α yⱼᵏ)
    yᵢᵏ⁺¹ = Σⱼ wᵢⱼ (yⱼᵏ + gⱼᵏ⁺¹ − gⱼᵏ),     gᵢᵏ = ∇Lᵢ(xᵢᵏ),   yᵢ⁰ = gᵢ⁰,   α = lr

One gradient per round. Because yᵏ⁺¹ needs the neighbours' gradients at xᵏ⁺¹, a round makes two
exchanges of one vector each (the tracker, then the parameters): 2 vectors per round, as in the
paper's compact count; round 0 sends only the parameters (y⁰ = g⁰ needs no mixing).
"""
from __future__ import annotations

import torch

from .base import Algorithm, Number, clone


def tracker_message(y: torch.Tensor, grad: torch.Tensor, g_prev: torch.Tensor) -> torch.Tensor:
    """yⱼᵏ + gⱼᵏ⁺¹ − gⱼᵏ, what the tracker mixing averages."""
    return y + grad - g_prev


def descent(theta: torch.Tensor, y: torch.Tensor, lr: Number) -> torch.Tensor:
    """xᵢᵏ − α yᵢᵏ, what the parameter mixing averages."""
    return theta - lr * y


class DSGT(Algorithm):
    name = "dsgt"
    hyperparameters = {}
    default_inner = None  # the step is the plain x − α y
    streams = ("y", "theta")
    state_names = ("y", "g_prev")

    def on_round_start(self, theta, grad):
        if self.y is None:
            self.y = clone(grad)
        else:
            (self.y,) = self.ctx.exchange({"y": tracker_message(self.y, grad, self.g_prev)}).mix()
        self.g_prev = clone(grad)

    def local_update(self, theta, grad):
        theta.copy_(descent(theta, self.y, self.ctx.hp("lr")))

    def on_round_end(self, theta):
        (theta_mixed,) = self.ctx.exchange({"theta": theta}).mix()
        theta.copy_(theta_mixed)

    def vectors_per_round(self):
        return 2
