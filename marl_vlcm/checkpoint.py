"""Checkpoints that load without executing code (``torch.load(weights_only=True)``), written atomically."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from marl_vlcm.io import atomic_path


def save_checkpoint(path: str | os.PathLike, payload: dict[str, Any]) -> None:
    """Write ``payload`` (tensors, state dicts, plain Python values) to ``path`` atomically."""
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def load_checkpoint(path: str | os.PathLike) -> dict[str, Any]:
    """Read a checkpoint written by :func:`save_checkpoint`; no pickled code is executed."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    return torch.load(path, map_location="cpu", weights_only=True)
