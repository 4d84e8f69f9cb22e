"""CoCoL: inexact mirror descent (DANE-like local subproblem) with gradient tracking.

Round k on robot i (paper Alg. 1; experiment-spec §2.1):

    θ̂ᵢ  ≈ argmin_θ  Lᵢ(θ) + ⟨θ, yᵢᵏ − gᵢᵏ⟩ + μ/2 ‖θ − θᵢᵏ‖²       (T inner steps from θᵢᵏ)
    θᵢᵏ⁺¹ = Σⱼ wᵢⱼ θ̂ⱼ
    yᵢᵏ⁺¹ = Σⱼ wᵢⱼ yⱼᵏ + gᵢᵏ⁺¹ − gᵢᵏ,        gᵢᵏ = ∇Lᵢ(θᵢᵏ),   yᵢ⁰ = gᵢ⁰

Each inner step follows  ∇Lᵢ(θ; batch) + (yᵢᵏ − gᵢᵏ) + μ(θ − θᵢᵏ).  Sent per round: θ̂ᵢ and yᵢᵏ (2 vectors).

tracking_gradient="reuse" (default): the first local step of round k+1 runs at θᵏ⁺¹, so its gradient
*is* gᵢᵏ⁺¹ and completes the tracking update: T gradients per round. "fresh" (the reference code):
gᵢᵏ⁺¹ is evaluated by the step closure on its own minibatch right after mixing: T + 1 per round.
"""
from __future__ import annotations

import torch

from .base import Algorithm, Number, clone, non_negative, positive_int


def local_direction(grad: torch.Tensor, theta: torch.Tensor, anchor: torch.Tensor, y: torch.Tensor,
                    g_anchor: torch.Tensor, mu: Number) -> torch.Tensor:
    """The inner step's direction  ∇Lᵢ(θ; batch) + (yᵢᵏ − gᵢᵏ) + μ(θ − θᵢᵏ)."""
    return grad + (y - g_anchor) + mu * (theta - anchor)


def tracker_update(y_mixed: torch.Tensor, g_new: torch.Tensor, g_old: torch.Tensor) -> torch.Tensor:
    """yᵢᵏ⁺¹ = Σⱼ wᵢⱼ yⱼᵏ + gᵢᵏ⁺¹ − gᵢᵏ, given the mixed trackers."""
    return y_mixed + g_new - g_old


class CoCoL(Algorithm):
    name = "cocol"
    hyperparameters = {
        "local_steps": positive_int("T, inner steps per round (paper codebase: primal_iterations)", 2),
        "mu": non_negative("μ, proximal weight of the local subproblem (paper codebase: tau)", 0.1),
    }
    default_inner = "adam"
    default_reset_inner = True  # the reference builds a new Adam every round
    state_names = ("y", "g_anchor", "anchor", "y_mixed")
    streams = ("theta", "y")
    options = {"tracking_gradient": ("reuse", ("reuse", "fresh"))}

    def on_round_start(self, theta, grad):
        if self.y is None:  # yᵢ⁰ = gᵢ⁰ = ∇Lᵢ(θ⁰)
            g0 = grad if self.tracking_gradient == "reuse" else self.ctx.fresh_gradient()
            self.y, self.g_anchor = clone(g0), clone(g0)
        elif self.tracking_gradient == "reuse":  # this gradient is ∇Lᵢ(θᵢᵏ⁺¹): finish yᵏ⁺¹
            self.y = tracker_update(self.y_mixed, grad, self.g_anchor)
            self.g_anchor = clone(grad)
            self.y_mixed = None
        self.anchor = clone(theta)
        self.ctx.reset_inner()

    def local_update(self, theta, grad):
        self.ctx.inner_step(local_direction(grad, theta, self.anchor, self.y, self.g_anchor, self.ctx.hp("mu")))

    def on_round_end(self, theta):
        theta_mixed, y_mixed = self.ctx.exchange({"theta": theta, "y": self.y}).mix()
        theta.copy_(theta_mixed)
        if self.tracking_gradient == "reuse":
            self.y_mixed = y_mixed  # completed by the next round's first gradient
        else:
            g_new = self.ctx.fresh_gradient()
            self.y = tracker_update(y_mixed, g_new, self.g_anchor)
            self.g_anchor = clone(g_new)

    def gradients_per_round(self):
        return self.steps_per_round() + (self.tracking_gradient == "fresh")

    def vectors_per_round(self):
        return 2
