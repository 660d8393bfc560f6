"""The muscle-coordination network of Generative GaitNet: (J^T A, tau_des - J^T P) -> 304 activations.

An MLP with ReLU hidden layers and a relu(tanh(x)) output, so activations lie in [0, 1). Its forward
pass can write into preallocated buffers (:meth:`MuscleCoordinationNetwork.forward_into`), which makes it
safe to record inside a CUDA graph together with the simulation kernels (no allocation during capture).
"""

from __future__ import annotations

import torch
from torch import nn

NETWORK_INPUT_SCALE = 200.0
"""Both halves of the network input are divided by this [N m] (Generative GaitNet)."""


class MuscleCoordinationNetwork(nn.Module):
    """MLP from the network input row (see :mod:`gaitwarp.kernels.pd`) to muscle activations.

    Args:
        input_size: Non-zeros of J^T plus rotational DoF (1230 + 50 for the full model).
        muscle_count: Output size (304).
        hidden: Hidden layer widths (the paper's 256 x 3 by default).
    """

    def __init__(self, input_size: int, muscle_count: int, hidden: tuple[int, ...] = (256, 256, 256)):
        super().__init__()
        sizes = (input_size, *hidden, muscle_count)
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in zip(sizes[:-1], sizes[1:]))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """Activations [batch, muscles] in [0, 1)."""
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return torch.relu(torch.tanh(self.layers[-1](x)))

    def buffers_for(self, batch: int, device: torch.device) -> list[torch.Tensor]:
        """Preallocated activations of every layer for :meth:`forward_into`."""
        return [torch.empty((batch, layer.out_features), device=device) for layer in self.layers]

    @torch.no_grad()
    def forward_into(self, x: torch.Tensor, buffers: list[torch.Tensor]) -> torch.Tensor:
        """:meth:`forward` without allocations: each layer writes into its buffer; returns the last."""
        for i, (layer, out) in enumerate(zip(self.layers, buffers)):
            torch.addmm(layer.bias, x, layer.weight.t(), out=out)
            if i < len(self.layers) - 1:
                out.relu_()
            else:
                out.tanh_().relu_()
            x = out
        return x
