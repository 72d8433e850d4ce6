"""Config of the learned MLP critic (light: no torch import)."""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import ClassVar

from marl_vlcm.critics.checkpoint import CONFIG, WEIGHTS, read_checkpoint_config  # noqa: F401  (re-exported)
from marl_vlcm.critics.modes import check_critic_mode

INPUTS = ("state", "observations")
# what MAPPO trains of an MLP critic (``critic.mode``, :mod:`marl_vlcm.critics.modes`)
MODES = ("full", "head", "frozen")


@dataclass
class MlpCriticConfig:
    """Centralized MLP critic.

    Attributes:
        name: registry name (``critic=mlp``).
        hidden: hidden layer widths.
        activation: ``tanh`` or ``relu``.
        per_agent_heads: one value per agent (else one team value copied to every agent); ``state`` inputs only.
        orthogonal_init: MAPPO's orthogonal init; ``False`` keeps PyTorch's default.
        lr: the critic's own learning rate.
        inputs: ``state`` (an MLP on the env's global ``"state"``, MAPPO's default) or ``observations``
            (team-size invariant: each agent's observation, zero-padded to ``obs_width``, with its world
            family and the steps left before the time limit, through one MLP, mean-pooled over agents,
            then a linear value head; the inputs a ``marl-vlcm pretrain-mlp`` critic is trained on, since
            the dataset records the agents' observations and not the env's state).
        obs_width / families / time_left: the ``observations`` encoder's input layout (as the MA-VLCM's).
        constraints: names of task constraints (Offroad's); non-empty, each agent's features also carry the
            one-hot code of the world's constraint among them (zeros where none is given): the structured
            alternative to stating the constraint in a prompt (``pretrain-mlp constraint_code=true``).
        checkpoint: a ``marl-vlcm pretrain critic=mlp`` (``pretrain-mlp``) checkpoint directory
            (``config.json`` + ``model.safetensors``): the critic starts from its weights and takes its
            architecture (``inputs``, ``hidden``, ``activation``, the layout).
        mode: what MAPPO trains (:mod:`marl_vlcm.critics.modes`): ``full`` (every weight, at ``lr``),
            ``head`` (the last linear layer only) or ``frozen`` (nothing: the pretrained critic as it is);
            ``head`` and ``frozen`` need a ``checkpoint``.
        frozen: deprecated: ``critic.frozen=true`` is ``critic.mode=frozen`` (``None``: unset).
    """

    MODES: ClassVar[tuple[str, ...]] = MODES

    name: str = "mlp"
    hidden: list[int] = field(default_factory=lambda: [256, 256])
    activation: str = "tanh"
    per_agent_heads: bool = False
    orthogonal_init: bool = True
    lr: float = 5e-4
    inputs: str = "state"
    obs_width: int = 96
    families: list[str] = field(default_factory=lambda: ["rware", "offroad"])
    time_left: bool = True
    constraints: list[str] = field(default_factory=list)
    checkpoint: str | None = None
    mode: str = "full"
    frozen: bool | None = None

    def __post_init__(self) -> None:
        if self.inputs not in INPUTS:
            raise ValueError(f"critic.inputs={self.inputs!r} is invalid; valid: {', '.join(INPUTS)}")
        if self.frozen is not None:
            warnings.warn("critic.frozen is deprecated: critic.frozen=true is critic.mode=frozen", DeprecationWarning,
                          stacklevel=3)
            if self.frozen and self.mode not in ("full", "frozen"):
                raise ValueError(f"critic.frozen=true (deprecated: critic.mode=frozen) contradicts "
                                 f"critic.mode={self.mode}; set critic.mode only")
            self.mode, self.frozen = "frozen" if self.frozen else self.mode, None
        check_critic_mode(self.name, self.mode, self.MODES)
        if self.mode != "full" and self.checkpoint is None:
            raise ValueError(f"critic.mode={self.mode} needs critic.checkpoint (a marl-vlcm pretrain critic=mlp "
                             "checkpoint): a critic from scratch that does not train in full would value states "
                             "with random weights")

    def check(self) -> None:
        """Before any work: a positive ``lr`` and, when set, a ``checkpoint`` that is a pretrain-mlp one."""
        from marl_vlcm.validation import check_positive

        check_positive("critic.lr", self.lr, "learning rate")
        if self.checkpoint is not None:
            read_checkpoint_config(self.checkpoint)

