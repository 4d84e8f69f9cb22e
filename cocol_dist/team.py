"""N copies of one model in one process, for the simulated network.

`StackedModel(template, robots)` holds every parameter of `template` stacked along dim 0 (robot i's
copy is row i), so the optimizer sees one (N, d) tensor and the algorithm's math runs batched over the
team. The models themselves run one robot after another through `functional_call` by default;
`vectorize=True` evaluates all robots at once with `torch.func.vmap` instead. vmap pays where batched
kernels do (MLPs, GPUs); for the small MNIST CNN on CPU it turns the convolutions into a slower grouped
convolution (docs/results/runtime.md), hence the default.
"""
from __future__ import annotations

from typing import Dict

import torch
from torch import nn
from torch.func import functional_call, vmap


class StackedModel(nn.Module):
    def __init__(self, template: nn.Module, robots: int, vectorize: bool = False):
        super().__init__()
        if robots < 1:
            raise ValueError(f"robots must be >= 1, got {robots}")
        if any(True for _ in template.buffers()):
            raise ValueError("StackedModel supports models without buffers (no BatchNorm running stats)")
        self.robots, self.vectorize = robots, vectorize
        self._names = [name for name, _ in template.named_parameters()]
        # every robot starts from the template's weights (identical θ⁰, as in the paper)
        self.stacked = nn.ParameterList(
            nn.Parameter(p.detach().unsqueeze(0).repeat(robots, *([1] * p.dim()))) for _, p in
            template.named_parameters())
        object.__setattr__(self, "_template", template)  # not a submodule: its own parameters stay out

    def _params(self) -> Dict[str, torch.Tensor]:
        return dict(zip(self._names, self.stacked))

    def forward(self, x: torch.Tensor, shared_input: bool = False) -> torch.Tensor:
        """x: (robots, batch, ...) — one batch per robot — or (batch, ...) with shared_input=True.
        Returns (robots, batch, ...)."""
        def one(params, inputs):
            return functional_call(self._template, params, (inputs,))
        if self.vectorize:
            return vmap(one, in_dims=(0, None if shared_input else 0))(self._params(), x)
        params = self._params()
        return torch.stack([one({k: v[i] for k, v in params.items()}, x if shared_input else x[i])
                            for i in range(self.robots)])

    def robot_state_dict(self, i: int) -> Dict[str, torch.Tensor]:
        """Robot i's weights as a plain state_dict of the template model."""
        return {name: p[i].detach().clone() for name, p in zip(self._names, self.stacked)}
