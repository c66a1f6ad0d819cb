"""Small multilayer perceptrons shared by the UVAE-SSM, the BNSSM and the numpy controller code.

Convention (the controller's exact-derivative code relies on it): ``tanh`` between layers, no
activation after the last layer. ``export_layers`` hands the weights to numpy so that the MPC can
evaluate the networks and their Jacobians without torch overhead.
"""

from __future__ import annotations

from itertools import pairwise
from typing import cast

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F


class MLP(nn.Module):
    """``Linear -> tanh -> ... -> Linear``; ``layers`` is the ordered list of ``nn.Linear``."""

    def __init__(self, n_in: int, n_hidden: int, n_out: int, n_hidden_layers: int = 2) -> None:
        super().__init__()
        sizes = [n_in] + [n_hidden] * n_hidden_layers + [n_out]
        self.layers = nn.ModuleList(nn.Linear(a, b) for a, b in pairwise(sizes))

    def forward(self, h: torch.Tensor) -> torch.Tensor:
        return mlp_apply(self.weights(), h)

    def weights(self) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """The layers' ``(weight, bias)`` parameters themselves (not copies: gradients flow through)."""
        return [(cast(nn.Linear, layer).weight, cast(nn.Linear, layer).bias) for layer in self.layers]


def mlp_apply(weights: list[tuple[torch.Tensor, torch.Tensor]], h: torch.Tensor) -> torch.Tensor:
    """``MLP.forward`` on ``MLP.weights()``: F.linear is what nn.Linear.forward calls, so this is the
    same computation without the module-call and attribute overhead that dominate a small MLP; a loop
    applying one MLP many times fetches its weights once."""
    last = len(weights) - 1
    for i, (w, b) in enumerate(weights):
        h = F.linear(h, w, b)
        if i < last:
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
