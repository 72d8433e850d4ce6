"""Network building blocks with MAPPO's orthogonal initialisation."""

from __future__ import annotations

import math

from torch import nn

ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU}


def activation_class(name: str) -> type[nn.Module]:
    """``tanh``/``relu`` to its module class; a ``ValueError`` lists the valid names otherwise."""
    if name not in ACTIVATIONS:
        raise ValueError(f"activation={name!r} is invalid; valid: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]


def orthogonal_init(module: nn.Module, gain: float) -> None:
    """Orthogonal weights with ``gain``, zero biases, for every ``nn.Linear`` in ``module``."""
    for layer in module.modules():
        if isinstance(layer, nn.Linear):
            nn.init.orthogonal_(layer.weight, gain)
            nn.init.zeros_(layer.bias)


def mlp(n_in: int, hidden: list[int], n_out: int, activation: str, out_gain: float) -> nn.Sequential:
    """MLP with orthogonal init (hidden gain sqrt(2), output gain ``out_gain``), as in MAPPO."""
    act, layers, width = activation_class(activation), [], n_in
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    net = nn.Sequential(*layers, nn.Linear(width, n_out))
    orthogonal_init(net, math.sqrt(2))
    orthogonal_init(net[-1], out_gain)
    return net
