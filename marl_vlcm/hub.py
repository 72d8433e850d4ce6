"""Pretrained-critic checkpoint cards: the ``config.json`` of an MA-VLCM checkpoint folder, read without
building the model, and hub ids resolved to local folders.

The card is the contract between ``marl-vlcm pretrain`` and whatever reads a pretrained critic's training
setting (``critic=vlcm``, ``evaluate-critic``, ``pretrain-mlp like=``): it names the model config, clip
convention, horizon, gamma, target, training data and recipe. It lives outside every critic package so
that a reader of the card need not import one.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CONFIG = "config.json"
# the tensors of a checkpoint folder: its own, and its LoRA adapters as peft writes them
WEIGHT_FILES = ("model.safetensors", "adapter/adapter_model.safetensors")
# format 3: the graph reads team-size-invariant inputs (own node features, relative edge features); the
# graphs of formats 1-2 read the other agents from fixed observation slots and cannot be converted
FORMAT, FORMAT_VERSION = "marl-vlcm/ma-vlcm", 3
SLOT_INPUTS = ("its graph module reads the other agents from fixed observation slots (inputs that depend on the "
               "team size); this version reads per-agent own features and per-edge relative features: retrain it "
               "with `marl-vlcm pretrain`")


class CheckpointVersionError(ValueError):
    """A checkpoint of another ``format_version`` than this code reads."""


def read_card(directory: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint folder.

    Raises:
        CheckpointVersionError: a checkpoint of another ``format_version``.
        ValueError: a damaged ``config.json`` (named), or a pretrain-mlp checkpoint (said so).
        FileNotFoundError: no checkpoint there.
    """
    from marl_vlcm.io import read_json

    directory = Path(directory)
    path = directory / CONFIG
    if path.is_file():
        card = read_json(path)
        if isinstance(card, dict) and card.get("format") == FORMAT:
            version = card.get("format_version")
            if version != FORMAT_VERSION:
                why = SLOT_INPUTS if isinstance(version, int) and version < FORMAT_VERSION else "upgrade marl-vlcm"
                raise CheckpointVersionError(f"{directory} is an MA-VLCM checkpoint of format_version {version!r}; "
                                             f"this version reads format_version {FORMAT_VERSION}: {why}")
            return card
    if path.is_file() and isinstance(card, dict) and {"inputs", "hidden", "training"} <= set(card):
        raise ValueError(f"{directory} is a pretrain-mlp checkpoint, not an MA-VLCM one: use it with critic=mlp "
                         "critic.checkpoint=..., or give an MA-VLCM checkpoint "
                         "(<marl-vlcm pretrain run_dir>/checkpoint)")
    raise FileNotFoundError(f"{directory}: not an MA-VLCM checkpoint (no {CONFIG} of format {FORMAT!r})")


# what a checkpoint's card must record for its clips to be cut as it was trained on (``save_pretrained`` of a
# bare model writes none of them; ``marl-vlcm pretrain`` writes all)
TRAINING_FIELDS = ("convention", "horizon", "gamma")


def check_card(directory: str | Path, card: dict[str, Any]) -> dict[str, Any]:
    """``card`` when it records how the checkpoint was trained (:data:`TRAINING_FIELDS`); a ``ValueError``
    naming the missing fields otherwise."""
    missing = [key for key in TRAINING_FIELDS if key not in card]
    if missing:
        raise ValueError(f"{directory} records no {', '.join(missing)} in its {CONFIG}: a bare save_pretrained folder "
                         "does not say which clips its model reads; use a checkpoint written by marl-vlcm pretrain "
                         "(<run_dir>/checkpoint)")
    return card


def check_finite_weights(directory: str | Path) -> None:
    """Raise a ``ValueError`` when a checkpoint folder's tensors hold a NaN or an infinity (a diverged model
    must not be evaluated or used as a critic), naming the tensors; a damaged file is named too."""
    from marl_vlcm.checkpoint import non_finite_tensors
    from marl_vlcm.io import read_safetensors

    bad = [f"{name}: {tensor}" for name in WEIGHT_FILES if (Path(directory) / name).is_file()
           for tensor in non_finite_tensors(read_safetensors(Path(directory) / name))]
    if bad:
        raise ValueError(f"checkpoint {directory} holds {len(bad)} non-finite tensor(s) ({', '.join(bad[:4])}); "
                         "refusing to use it (its training diverged: use an earlier checkpoint)")


def check_mappo_checkpoint(directory: str | Path) -> dict[str, Any]:
    """The card of an MA-VLCM checkpoint fit to be MAPPO's critic: trained on ``causal`` clips with the
    ``previous`` actions, with finite weights; a ``ValueError`` says what is wrong otherwise."""
    card = check_card(directory, read_card(directory))
    if card["convention"] != "causal":
        raise ValueError(f"critic.checkpoint={directory} was trained on {card['convention']!r} clips: "
                         "those read the H frames after a step, which do not exist while MAPPO collects; "
                         "pretrain with data.clip.convention=causal for a MAPPO critic")
    if card.get("actions", "current") != "previous":
        raise ValueError(f"critic.checkpoint={directory} was trained with each step's own action: "
                         "a baseline V(s_t) must not see a_t; pretrain with data.clip.actions=previous")
    check_finite_weights(directory)
    return card


def resolve(path_or_hub_id: str | Path, revision: str | None = None, **hub_kwargs: Any) -> Path:
    """A local checkpoint folder: the path itself, or the hub repository's snapshot at ``revision``
    (downloaded, or from the local cache with ``local_files_only=True`` or ``HF_HUB_OFFLINE=1``)."""
    if Path(path_or_hub_id).is_dir():
        return Path(path_or_hub_id)
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(str(path_or_hub_id), revision=revision, **hub_kwargs))
