"""Config of the learned MLP critic (light: no torch import)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

INPUTS = ("state", "observations")
CONFIG, WEIGHTS = "config.json", "model.safetensors"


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
        checkpoint: a ``marl-vlcm pretrain-mlp`` checkpoint directory (``config.json`` +
            ``model.safetensors``): the critic starts from its weights and takes its architecture
            (``inputs``, ``hidden``, ``activation``, the layout); MAPPO then keeps training it at ``lr``.
    """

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
    frozen: bool = False

    def __post_init__(self) -> None:
        if self.inputs not in INPUTS:
            raise ValueError(f"critic.inputs={self.inputs!r} is invalid; valid: {', '.join(INPUTS)}")
        if self.frozen and self.checkpoint is None:
            raise ValueError("critic.frozen=true needs critic.checkpoint (a marl-vlcm pretrain-mlp checkpoint): a "
                             "frozen critic from scratch would value every state with random weights")

    def check(self) -> None:
        """Before any work: a positive ``lr`` and, when set, a ``checkpoint`` that is a pretrain-mlp one."""
        from marl_vlcm.validation import check_positive

        check_positive("critic.lr", self.lr, "learning rate")
        if self.checkpoint is not None:
            read_checkpoint_config(self.checkpoint)


def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a ``marl-vlcm pretrain-mlp`` checkpoint directory; a ``FileNotFoundError`` or
    ``ValueError`` names the directory and says what it is instead (an MA-VLCM checkpoint: ``critic=vlcm``)."""
    from marl_vlcm.hub import FORMAT
    from marl_vlcm.io import read_json

    directory = Path(directory)
    missing = [name for name in (CONFIG, WEIGHTS) if not (directory / name).is_file()]
    if missing:
        raise FileNotFoundError(f"critic.checkpoint={directory} is not a pretrain-mlp checkpoint: missing "
                                f"{', '.join(missing)}")
    config = read_json(directory / CONFIG)
    if isinstance(config, dict) and config.get("format") == FORMAT:
        raise ValueError(f"critic.checkpoint={directory} is an MA-VLCM checkpoint (marl-vlcm pretrain), not a "
                         "pretrain-mlp one: use critic=vlcm for it, or give critic=mlp a marl-vlcm pretrain-mlp "
                         "checkpoint (<run_dir>/checkpoint)")
    if not isinstance(config, dict) or not {"inputs", "hidden", "training"} <= set(config):
        raise ValueError(f"critic.checkpoint={directory} is not a pretrain-mlp checkpoint: {directory / CONFIG} "
                         "lacks its architecture (inputs, hidden) and training record")
    return config
