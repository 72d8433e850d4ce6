"""Pretrained-critic checkpoint cards: the ``config.json`` of an MA-VLCM checkpoint folder, read without
building the model, and hub ids resolved to local folders.

The card is the contract between ``marl-vlcm pretrain`` and whatever reads a pretrained critic's training
setting (``critic=vlcm``, ``evaluate-critic``, ``pretrain-mlp like=``): it names the model config, clip
convention, horizon, gamma, target, training data and recipe. It lives outside every critic package so
that a reader of the card need not import one.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

CONFIG = "config.json"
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
        FileNotFoundError: no checkpoint there.
    """
    directory = Path(directory)
    path = directory / CONFIG
    if path.is_file():
        card = json.loads(path.read_text())
        if card.get("format") == FORMAT:
            version = card.get("format_version")
            if version != FORMAT_VERSION:
                why = SLOT_INPUTS if isinstance(version, int) and version < FORMAT_VERSION else "upgrade marl-vlcm"
                raise CheckpointVersionError(f"{directory} is an MA-VLCM checkpoint of format_version {version!r}; "
                                             f"this version reads format_version {FORMAT_VERSION}: {why}")
            return card
    raise FileNotFoundError(f"{directory}: not an MA-VLCM checkpoint (no {CONFIG} of format {FORMAT!r})")


def resolve(path_or_hub_id: str | Path, revision: str | None = None, **hub_kwargs: Any) -> Path:
    """A local checkpoint folder: the path itself, or the hub repository's snapshot at ``revision``
    (downloaded, or from the local cache with ``local_files_only=True`` or ``HF_HUB_OFFLINE=1``)."""
    if Path(path_or_hub_id).is_dir():
        return Path(path_or_hub_id)
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(str(path_or_hub_id), revision=revision, **hub_kwargs))
