"""Networks of many trucks of many swarms held in the same tensors.

A :class:`BatchedMLP` is ``K`` independent MLPs (``K = swarms x trucks``): the
weights of layer ``l`` are one ``(K, in, out)`` tensor and a forward pass is a
batched matrix multiply, so 64 swarms cost one kernel launch per layer instead
of 64. Network ``k`` only ever sees its own slice ``x[k]``: no parameters are
shared between trucks or swarms.
"""

from __future__ import annotations

import math
from itertools import pairwise

import torch
from torch import nn


class BatchedMLP(nn.Module):
    """``K`` MLPs ``in -> hidden -> hidden -> out`` with ReLU; input ``(K, batch, in)``."""

    def __init__(self, k: int, sizes: list[int], generators: list[torch.Generator] | None = None) -> None:
        super().__init__()
        self.k = k
        self.sizes = sizes
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in pairwise(sizes):
            w = torch.empty(k, fan_in, fan_out)
            b = torch.empty(k, 1, fan_out)
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default init, per network
            for i in range(k):
                gen = generators[i] if generators else None
                w[i].uniform_(-bound, bound, generator=gen)
                b[i].uniform_(-bound, bound, generator=gen)
            self.weights.append(nn.Parameter(w))
            self.biases.append(nn.Parameter(b))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b, x, w)
            if i < last:
                x = torch.relu(x)
        return x

    def single(self, index: int) -> nn.Sequential:
        """Network ``index`` as a plain ``nn.Sequential`` (for export and inspection)."""
        layers: list[nn.Module] = []
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            lin = nn.Linear(w.shape[1], w.shape[2])
            with torch.no_grad():
                lin.weight.copy_(w[index].T)
                lin.bias.copy_(b[index, 0])
            layers.append(lin)
            if i < last:
                layers.append(nn.ReLU())
        return nn.Sequential(*layers)


def soft_update(target: nn.Module, source: nn.Module, tau: float) -> None:
    with torch.no_grad():
        for t, s in zip(target.parameters(), source.parameters(), strict=True):
            t.lerp_(s, tau)
