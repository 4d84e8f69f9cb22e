"""The model's trainable parameters in one contiguous (R, d) buffer.

Every trainable parameter is re-pointed into a view of `flat`, so the algorithms work on a single
vector θ per robot, a message is one buffer, and no step copies per parameter tensor. Row r belongs to
the process's r-th robot: one row in a gloo process (the model's own parameters, any shapes), N rows in
a simulated team (parameters stacked along dim 0 by `cd.StackedModel`).
"""
from __future__ import annotations

from typing import List, Sequence

import torch


class FlatParameters:
    """`flat` (R, d) holding the parameters of `param_groups`, and the gradient gathered the same way."""

    def __init__(self, param_groups: Sequence[dict], robots: int, stacked: bool):
        every = [p for g in param_groups for p in g["params"]]
        if not every:
            raise ValueError("DecentralizedOptimizer got no parameters")
        # As torch.optim: a parameter that takes no gradient is never touched. Frozen ones
        # (requires_grad=False) stay out of the flat buffer, so they are neither updated nor sent.
        self.frozen = [p for p in every if not p.requires_grad]
        params = [p for p in every if p.requires_grad]
        if not params:
            raise ValueError(f"DecentralizedOptimizer got {len(every)} parameters, all with requires_grad=False: "
                             "nothing to train")
        dtype, device = params[0].dtype, params[0].device
        for i, p in enumerate(params):
            if p.dtype != dtype or p.device != device:
                raise ValueError(f"all parameters must share one dtype and device (parameter {i} is {p.dtype} "
                                 f"on {p.device}, parameter 0 is {dtype} on {device})")
            if stacked and (p.dim() == 0 or p.shape[0] != robots):
                raise ValueError(f"the simulated network holds {robots} robots: every parameter must be stacked "
                                 f"along dim 0 (parameter {i} has shape {tuple(p.shape)}); use cd.StackedModel")
        self.robots = robots
        self.tensor_sizes = tuple(p.numel() // robots for p in params)  # one robot's entries per tensor
        self.numel = sum(self.tensor_sizes)  # d, the entries of one robot's model
        self.flat = torch.empty(robots, self.numel, dtype=dtype, device=device)  # robot r's θ is row r
        self.grad = torch.zeros_like(self.flat)
        self.slices: List[slice] = []  # per param group, its slice of dim 1 (a group's parameters are contiguous)
        offset, k = 0, 0
        with torch.no_grad():
            for group in param_groups:
                start = offset
                for p in group["params"]:
                    if not p.requires_grad:
                        continue
                    view = self.flat[:, offset:offset + self.tensor_sizes[k]].view(p.shape)
                    view.copy_(p)
                    p.data = view  # the parameter now lives in the flat buffer
                    offset += self.tensor_sizes[k]
                    k += 1
                self.slices.append(slice(start, offset))
        self.params = params
        self._pointers = [p.data_ptr() for p in params]

    def gather_gradient(self, out: torch.Tensor, rank: int, round: int) -> torch.Tensor:
        """The parameters' `.grad` into `out` (R, d); refuses parameters that moved or changed
        requires_grad since construction, and a step without any gradient."""
        for i, (p, ptr) in enumerate(zip(self.params, self._pointers)):
            if p.data_ptr() != ptr:
                raise RuntimeError(f"rank {rank}: parameter {i} (shape {tuple(p.shape)}) no longer lives in "
                                   "the optimizer's flat buffer — was the model moved (.to/.cuda) or p.data "
                                   "replaced after the optimizer was built? Build the optimizer last.")
        changed = [i for i, p in enumerate(self.params) if not p.requires_grad] + \
            [i for i, p in enumerate(self.frozen) if p.requires_grad]
        if changed:
            raise RuntimeError(f"rank {rank}, round {round}: {len(changed)} parameter(s) changed "
                               "requires_grad after the optimizer was built; which parameters travel is fixed "
                               "at construction: build a new DecentralizedOptimizer (and its state) after "
                               "freezing or unfreezing")
        grads = [p.grad for p in self.params]
        if all(g is None for g in grads):
            raise RuntimeError(f"rank {rank}, round {round}: step() found no gradients; "
                               "call loss.backward() before opt.step()")
        torch.cat([(g if g is not None else torch.zeros_like(p)).reshape(self.robots, -1)
                   for g, p in zip(grads, self.params)], dim=-1, out=out)
        return out
