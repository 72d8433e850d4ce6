"""``marl-vlcm convert-checkpoint src=OLD dst=NEW``: an MA-VLCM checkpoint of the old format
(``critic.safetensors`` + ``critic.json``) rewritten in the current one (``config.json``, ``model.safetensors``,
a peft ``adapter/``, ``tokenizer.json``, a model card)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from omegaconf import MISSING

from marl_vlcm.hub import LEGACY_CARD, LEGACY_WEIGHTS, SLOT_INPUTS, CheckpointVersionError


@dataclass
class ConvertCheckpointConfig:
    """Attributes:
        src: the old checkpoint folder.
        dst: where the converted checkpoint goes (``run_dir``).
    """

    src: str = MISSING
    dst: str = MISSING
    run_dir: str = "runs/convert-checkpoint"


def convert_checkpoint(src: str | Path, dst: str | Path) -> Path:
    """Convert an old-format checkpoint (``critic.safetensors`` + ``critic.json``) into the current layout.

    The tiny backbone's tokenizer is built now and must fit the old card's fingerprint (vocabulary size);
    a real backbone is loaded from its hub id or folder as before.
    """
    from safetensors.torch import load_file

    from marl_vlcm.critics.vlcm.checkpoint import backbone_fingerprint, model_config
    from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, save_critic

    src = Path(src)
    if not (src / LEGACY_CARD).is_file():
        raise FileNotFoundError(f"{src}: no {LEGACY_CARD}; nothing to convert")
    card = json.loads((src / LEGACY_CARD).read_text())
    model = VisionLanguageCritic(model_config(card))
    found = backbone_fingerprint(model.backbone)
    old = card.get("backbone", {})
    if any(found[k] != old[k] for k in ("model_type", "hidden_size", "vocab_size", "layers") if k in old):
        raise ValueError(f"{src} was trained on backbone {old}; the backbone built now is {found}")
    state = load_file(str(src / LEGACY_WEIGHTS))
    if any(k.startswith("graph.") for k in state) and not any(k.startswith("graph.edge_encoders.") for k in state):
        raise CheckpointVersionError(f"{src} cannot be converted: {SLOT_INPUTS}")
    missing = set(model.trainable_state_dict()) - set(state)
    unexpected = set(state) - set(model.state_dict())
    if missing or unexpected:
        raise ValueError(f"{src} does not fit its model: missing {sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    model.load_state_dict(state, strict=False)
    return save_critic(dst, model, {k: v for k, v in card.items() if k not in ("model", "backbone")})


def run(cfg: ConvertCheckpointConfig) -> str:
    path = convert_checkpoint(cfg.src, cfg.dst)
    print(f"converted {cfg.src} -> {path}")
    return str(path)


def register_configs() -> None:
    """Store :class:`ConvertCheckpointConfig` as Hydra's ``convert-checkpoint`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="convert-checkpoint", node=ConvertCheckpointConfig)
