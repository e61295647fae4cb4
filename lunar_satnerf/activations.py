"""Hidden-layer activations of the field's MLPs, and the MLP itself.

``relu``
    ``max(x, 0)``, with the usual Kaiming-uniform initialisation of PyTorch's ``nn.Linear``.
``gaussian``
    ``exp(-x^2 / (2 s^2))`` (GARF, Chng et al. 2022; "Beyond periodicity", Ramasinghe & Lucey
    2022): a non-periodic activation that fits high frequencies without a positional encoding,
    so it works on raw coordinates. ``s`` (``gaussian_scale``) sets the bandwidth; weights are
    drawn so that pre-activations have a standard deviation of about ``s`` at initialisation,
    which keeps most units off the Gaussian's flat tails.

>>> import torch
>>> g = GaussianActivation(0.5)
>>> round(float(g(torch.tensor(0.5))), 6)  # exp(-1/2)
0.606531
"""

from __future__ import annotations

import math

import torch
from torch import nn

from .errors import ConfigError

__all__ = ["ACTIVATIONS", "GaussianActivation", "make_activation", "MLP"]

ACTIVATIONS = ("relu", "gaussian")


class GaussianActivation(nn.Module):
    """``exp(-x^2 / (2 s^2))``, elementwise; ``s`` is a fixed positive scale."""

    def __init__(self, scale: float = 0.1):
        super().__init__()
        if not scale > 0:
            raise ConfigError(f"gaussian_scale must be > 0, got {scale}")
        self.scale = float(scale)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return torch.exp(-0.5 * (x / self.scale) ** 2)

    def extra_repr(self) -> str:
        return f"scale={self.scale}"


def make_activation(name: str, scale: float = 0.1) -> nn.Module:
    """``"relu"`` -> :class:`torch.nn.ReLU`, ``"gaussian"`` -> :class:`GaussianActivation`."""
    if name == "relu":
        return nn.ReLU()
    if name == "gaussian":
        return GaussianActivation(scale)
    raise ConfigError(f"unknown activation {name!r}; use one of {', '.join(ACTIVATIONS)}")


class MLP(nn.Module):
    """A fully connected network ``in_dim -> layers x hidden -> out_dim``.

    The hidden layers use ``activation``; the output layer is linear. ``skips`` lists hidden
    layers (0-based) whose input is concatenated with the network input (NeRF's skip at layer
    4). ``layers = 0`` is a single linear map.

    With the Gaussian activation the weights of each hidden layer are drawn from
    ``N(0, s^2 / fan_in)`` and biases start at 0, so pre-activations start with a standard
    deviation of about ``s`` times the root-mean-square of the layer input (of order 1).
    """

    def __init__(self, in_dim: int, hidden: int, layers: int, out_dim: int, activation: str = "relu",
                 gaussian_scale: float = 0.1, skips: tuple[int, ...] = (), out_bias: float = 0.0):
        super().__init__()
        if layers < 0 or hidden < 1 or out_dim < 1 or in_dim < 1:
            raise ConfigError(f"an MLP needs layers >= 0 and positive widths, got in={in_dim}, hidden={hidden}, "
                              f"layers={layers}, out={out_dim}")
        self.skips = tuple(int(s) for s in skips if 0 < int(s) < layers)
        self.linears = nn.ModuleList()
        width = in_dim
        for k in range(layers):
            if k in self.skips:
                width += in_dim
            self.linears.append(nn.Linear(width, hidden))
            width = hidden
        self.out = nn.Linear(width, out_dim)
        self.act = make_activation(activation, gaussian_scale)
        self.out_dim = out_dim
        if activation == "gaussian":
            for lin in self.linears:
                nn.init.normal_(lin.weight, std=gaussian_scale / math.sqrt(lin.in_features))
                nn.init.zeros_(lin.bias)
        nn.init.constant_(self.out.bias, out_bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x
        for k, lin in enumerate(self.linears):
            if k in self.skips:
                h = torch.cat([h, x], dim=-1)
            h = self.act(lin(h))
        return self.out(h)
