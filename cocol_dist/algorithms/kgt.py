"""K-GT: local SGD with gradient-tracking corrections (experiment-spec §2.4).

Round k on robot i, with γ = lr, T local steps, outer step α:

    z ← xᵢᵏ;  T times:  z ← z − γ (∇Lᵢ(z; batch) + cᵢ)
    yᵢ = (xᵢᵏ − z) / (T γ)                               (average corrected gradient)
    cᵢ ← cᵢ − yᵢ + Σⱼ wᵢⱼ yⱼ
    xᵢᵏ⁺¹ = Σⱼ wᵢⱼ (xⱼᵏ − T γ α yⱼ)                      (= Σⱼ wᵢⱼ zⱼ for α = 1)

cᵢ⁰ = 0 (the reference's init_grads has no effect). Sent per round: yᵢ and xᵢ − Tγα yᵢ (2 vectors).
"""
from __future__ import annotations

import torch

from .base import Algorithm, Number, clone, positive, positive_int


def corrected_gradient(grad: torch.Tensor, correction: torch.Tensor) -> torch.Tensor:
    """The local step's direction ∇Lᵢ(z; batch) + cᵢ."""
    return grad + correction


def average_corrected_gradient(anchor: torch.Tensor, z: torch.Tensor, step: Number) -> torch.Tensor:
    """yᵢ = (xᵢᵏ − z) / (T γ), with step = T γ."""
    return (anchor - z) / step


def parameter_message(anchor: torch.Tensor, y: torch.Tensor, step: Number, outer_lr: Number) -> torch.Tensor:
    """xᵢᵏ − T γ α yᵢ, what the parameter mixing averages."""
    return anchor - step * outer_lr * y


def correction_update(correction: torch.Tensor, y: torch.Tensor, y_mixed: torch.Tensor) -> torch.Tensor:
    """cᵢ − yᵢ + Σⱼ wᵢⱼ yⱼ."""
    return correction + (y_mixed - y)


class KGT(Algorithm):
    name = "kgt"
    hyperparameters = {
        "local_steps": positive_int("T, local SGD steps per round (t_local)", 5),
        "outer_lr": positive("α, outer step size (alpha)", 1.0),
    }
    default_inner = "sgd"
    streams = ("y", "theta")
    state_names = ("anchor", "correction")

    def on_round_start(self, theta, grad):
        self.anchor = clone(theta)
        if self.correction is None:
            self.correction = torch.zeros_like(theta)

    def local_update(self, theta, grad):
        self.ctx.inner_step(corrected_gradient(grad, self.correction))

    def on_round_end(self, theta):
        step = self.steps_per_round() * self.ctx.hp("lr")
        y = average_corrected_gradient(self.anchor, theta, step)
        y_mixed, x_mixed = self.ctx.exchange(
            {"y": y, "theta": parameter_message(self.anchor, y, step, self.ctx.hp("outer_lr"))}).mix()
        self.correction = correction_update(self.correction, y, y_mixed)
        theta.copy_(x_mixed)

    def vectors_per_round(self):
        return 2
