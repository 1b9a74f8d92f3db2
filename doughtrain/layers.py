"""The one building block every model shares."""

from __future__ import annotations

from torch import nn


def mlp(*sizes: int, last_relu: bool = False) -> nn.Sequential:
    """MLP(l1, ..., ld): Linear layers with ReLU between them and none after the last
    (thesis A.2), unless last_relu."""
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2 or last_relu:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)
