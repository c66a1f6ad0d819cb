"""Small multilayer perceptrons shared by the UVAE-SSM, the BNSSM and the numpy controller code.

Convention (the controller's exact-derivative code relies on it): ``tanh`` between layers, no
activation after the last layer. ``export_layers`` hands the weights to numpy so that the MPC can
evaluate the networks and their Jacobians without torch overhead.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
import torch
from torch import nn


class MLP(nn.Module):
    """``Linear -> tanh -> ... -> Linear``; ``layers`` is the ordered list of ``nn.Linear``."""

    def __init__(self, n_in: int, n_hidden: int, n_out: int, n_hidden_layers: int = 2) -> None:
        super().__init__()
        sizes = [n_in] + [n_hidden] * n_hidden_layers + [n_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise(sizes))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        for i, layer in enumerate(self.layers):
            h = layer(h)
            if i < len(self.layers) - 1:
                h = torch.tanh(h)
        return h


def export_layers(mlp: MLP) -> list[tuple[np.ndarray, np.ndarray]]:
    """The MLP's ``(W, b)`` pairs as float64 numpy arrays, ``W`` of shape ``(out, in)``."""
    return [
        (
            layer.weight.detach().cpu().double().numpy().copy(),
            layer.bias.detach().cpu().double().numpy().copy(),
        )
        for layer in mlp.layers
    ]


def mlp_forward_numpy(layers: list[tuple[np.ndarray, np.ndarray]], h: np.ndarray) -> np.ndarray:
    """Reference numpy forward pass of an exported MLP (``h`` of shape ``(..., in)``)."""
    for i, (w, b) in enumerate(layers):
        h = h @ w.T + b
        if i < len(layers) - 1:
            h = np.tanh(h)
    return h
