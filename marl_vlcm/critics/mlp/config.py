"""Config of the learned MLP critic (light: no torch import)."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass
class MlpCriticConfig:
    """Centralized MLP on the global ``"state"``.

    Attributes:
        name: registry name (``critic=mlp``).
        hidden: hidden layer widths.
        activation: ``tanh`` or ``relu``.
        per_agent_heads: one value per agent (else one team value copied to every agent).
        orthogonal_init: MAPPO's orthogonal init; ``False`` keeps PyTorch's default.
        lr: the critic's own learning rate.
    """

    name: str = "mlp"
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    per_agent_heads: bool = False
    orthogonal_init: bool = True
    lr: float = 5e-4
