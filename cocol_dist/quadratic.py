"""A heterogeneous least-squares team problem: robot i holds fᵢ(θ) = ½‖Aᵢθ − bᵢ‖².

Small enough to solve exactly, θ* = (Σ AᵢᵀAᵢ)⁻¹ Σ Aᵢᵀbᵢ, so the demo and the tests can measure the
distance of every robot to the true team optimum. Every rank builds the same problem from the seed.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch


@dataclass
class LeastSquares:
    A: torch.Tensor  # (n, m, d)
    b: torch.Tensor  # (n, m)

    @classmethod
    def random(cls, n: int, dim: int = 10, rows: int = 20, heterogeneity: float = 1.0, seed: int = 0,
               dtype=torch.float64) -> "LeastSquares":
        """Each robot's rows and targets come from its own distribution (shifted optimum), so local
        minimizers differ from θ* by an amount set by `heterogeneity`."""
        g = torch.Generator().manual_seed(seed)
        A = torch.randn(n, rows, dim, generator=g, dtype=dtype) / rows ** 0.5
        local_opt = torch.randn(1, dim, generator=g, dtype=dtype) + heterogeneity * torch.randn(n, dim, generator=g,
                                                                                               dtype=dtype)
        b = torch.einsum("nmd,nd->nm", A, local_opt) + 0.1 * torch.randn(n, rows, generator=g, dtype=dtype)
        return cls(A, b)

    @property
    def dim(self) -> int:
        return self.A.shape[-1]

    def optimum(self) -> torch.Tensor:
        H = torch.einsum("nmd,nme->de", self.A, self.A)
        return torch.linalg.solve(H, torch.einsum("nmd,nm->d", self.A, self.b))

    def loss(self, i: int, theta: torch.Tensor, rows=None) -> torch.Tensor:
        A, b = (self.A[i], self.b[i]) if rows is None else (self.A[i][rows], self.b[i][rows])
        return 0.5 * (A @ theta - b).pow(2).sum()
