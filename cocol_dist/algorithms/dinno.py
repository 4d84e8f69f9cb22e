"""DiNNO: consensus ADMM with an inexact primal step (experiment-spec §2.2).

Round k on robot i, with ρₖ = ρ · s^(k+1) (the reference scales ρ before its first use):

    λᵢ ← λᵢ + ρₖ Σ_{j∈Nᵢ} (θᵢᵏ − θⱼᵏ)
    θᵢᵏ⁺¹ ≈ argmin_θ  Lᵢ(θ) + ⟨θ, λᵢ⟩ + ρₖ Σ_{j∈Nᵢ} ‖θ − (θᵢᵏ + θⱼᵏ)/2‖²    (T inner steps from θᵢᵏ)

Each inner step follows  ∇Lᵢ(θ; batch) + λᵢ + 2ρₖ Σⱼ (θ − (θᵢᵏ + θⱼᵏ)/2).
Sent per round: θᵢᵏ (1 vector), at the start of the round. λᵢ⁰ = 0.
"""
from __future__ import annotations

import torch

from .base import Algorithm, Number, positive, positive_int


def penalty(rho: Number, rho_scaling: Number, round: int) -> Number:
    """ρₖ = ρ · s^(k+1)."""
    return rho * rho_scaling ** (round + 1)


def dual_update(dual: torch.Tensor, rho_k: Number, degree: torch.Tensor, theta: torch.Tensor,
                neighbor_sum: torch.Tensor) -> torch.Tensor:
    """λᵢ + ρₖ Σ_{j∈Nᵢ} (θᵢᵏ − θⱼᵏ), with Σⱼ θⱼᵏ the neighbour sum and |Nᵢ| the degree."""
    return dual + rho_k * (degree * theta - neighbor_sum)


def midpoints(degree: torch.Tensor, theta: torch.Tensor, neighbor_sum: torch.Tensor) -> torch.Tensor:
    """Σ_{j∈Nᵢ} (θᵢᵏ + θⱼᵏ)/2, the points the penalty pulls towards."""
    return (degree * theta + neighbor_sum) / 2


def local_direction(grad: torch.Tensor, theta: torch.Tensor, dual: torch.Tensor, rho_k: Number,
                    degree: torch.Tensor, pull: torch.Tensor) -> torch.Tensor:
    """The inner step's direction  ∇Lᵢ(θ; batch) + λᵢ + 2ρₖ Σⱼ (θ − (θᵢᵏ + θⱼᵏ)/2)."""
    return grad + dual + 2 * rho_k * (degree * theta - pull)


class DiNNO(Algorithm):
    name = "dinno"
    hyperparameters = {
        "local_steps": positive_int("T, inner steps per round (primal_iterations)", 2),
        "rho": positive("ρ, initial penalty (rho_init)", 0.5),
        "rho_scaling": positive("s, per-round growth of ρ (rho_scaling)", 1.0003),
    }
    default_inner = "adam"
    default_reset_inner = True
    streams = ("theta",)
    state_names = ("dual", "pull")  # pull = Σⱼ (θᵢᵏ + θⱼᵏ)/2, the midpoints the penalty pulls towards

    def rho_now(self):
        return penalty(self.ctx.hp("rho"), self.ctx.hp("rho_scaling"), self.ctx.round)

    def on_round_start(self, theta, grad):
        (neighbor_sum,) = self.ctx.exchange({"theta": theta}).neighbor_sum()
        degree = self.ctx.degree()
        if self.dual is None:
            self.dual = torch.zeros_like(theta)
        self.dual = dual_update(self.dual, self.rho_now(), degree, theta, neighbor_sum)
        self.pull = midpoints(degree, theta, neighbor_sum)
        self.ctx.reset_inner()

    def local_update(self, theta, grad):
        self.ctx.inner_step(local_direction(grad, theta, self.dual, self.rho_now(), self.ctx.degree(), self.pull))

    def vectors_per_round(self):
        return 1
