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


def mlp(n_in: int, hidden: list[int], n_out: int, activation: str, out_gain: float | None) -> nn.Sequential:
    """MLP with orthogonal init (hidden gain sqrt(2), output gain ``out_gain``) as in MAPPO, or PyTorch's
    default init when ``out_gain`` is ``None``."""
    act, layers, width = activation_class(activation), [], n_in
    for h in hidden:
        layers += [nn.Linear(width, h), act()]
        width = h
    net = nn.Sequential(*layers, nn.Linear(width, n_out))
    if out_gain is not None:
        orthogonal_init(net, math.sqrt(2))
        orthogonal_init(net[-1], out_gain)
    return net


PRECISIONS = {"fp32": None, "bf16": "bfloat16"}


def autocast_dtype(precision: str):
    """``fp32`` -> ``None`` (no autocast), ``bf16`` -> ``torch.bfloat16``; a ``ValueError`` otherwise."""
    import torch

    if precision not in PRECISIONS:
        raise ValueError(f"precision={precision!r} is invalid; valid: {', '.join(PRECISIONS)}")
    return None if PRECISIONS[precision] is None else getattr(torch, PRECISIONS[precision])


def fp32_outputs(module: nn.Module, args, output):
    """Forward hook: ``module``'s tensor outputs (a tensor or a tuple of them) cast to fp32.

    Registered on the actor's network, so that under the learner's bf16 autocast the distribution is still
    computed from fp32 parameters; a no-op in fp32 (``.float()`` of an fp32 tensor is the tensor itself).
    A hook rather than a wrapper module, so that the network's state keys do not depend on the precision."""
    if isinstance(output, tuple):
        return tuple(o.float() for o in output)
    return output.float()


def check_device(device: str, key: str = "device") -> None:
    """Raise a ``ValueError`` naming ``key`` and the usable devices when ``device`` does not exist here
    (``cuda`` without CUDA would otherwise fail deep inside ``.to()``)."""
    import torch

    usable = ["cpu"] + ([f"cuda:{i}" for i in range(torch.cuda.device_count())] if torch.cuda.is_available() else [])
    try:
        parsed = torch.device(device)
    except (RuntimeError, TypeError) as exc:
        raise ValueError(f"{key}={device!r} is invalid ({exc}); usable here: {', '.join(usable)}") from exc
    if parsed.type == "cpu":
        return
    if parsed.type == "cuda" and torch.cuda.is_available() and (parsed.index or 0) < torch.cuda.device_count():
        return
    reason = "CUDA is not available on this machine" if parsed.type == "cuda" and not torch.cuda.is_available() \
        else "no such device here"
    raise ValueError(f"{key}={device!r} is invalid: {reason}; usable here: {', '.join(usable)}")
