"""The two words of a pretrained critic's training, each checked here and nowhere else (light: no imports).

- ``model.adapters`` (pretraining, :data:`ADAPTERS`): what a pretrained model carries beside its own
  modules. The MA-VLCM's graph, projection, embeddings and heads always train in pretraining; ``none`` keeps
  the backbone as it is, ``lora`` adds LoRA adapters to it (trained too).
- ``critic.mode`` (MAPPO, :data:`CRITIC_MODES`): what MAPPO trains of its critic: ``full`` (every parameter,
  a critic from scratch or a pretrained MLP tuned), ``head`` (the value head only, and the MA-VLCM's interval
  head), ``lora`` (the MA-VLCM's LoRA adapters and heads), ``frozen`` (nothing). Each critic config names the
  modes it serves in ``MODES``.

Before this vocabulary the pretraining config said ``model.mode=frozen|lora`` (and checkpoints' ``config.json``
still do), although ``frozen`` trained the graph, projection and heads; :data:`LEGACY_MODEL_MODES` maps it:
``frozen -> none``, ``lora -> lora``. The MLP's ``critic.frozen=true`` is ``critic.mode=frozen``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

ADAPTERS = ("none", "lora")
CRITIC_MODES = ("full", "head", "lora", "frozen")
# ``model.mode`` of commands and checkpoints before ``model.adapters`` -> its ``model.adapters``
LEGACY_MODEL_MODES = {"frozen": "none", "lora": "lora"}
# the critic modes whose critic predicts returns on its pretraining scale (PopArt normalisation would misread it)
PRETRAINED_SCALE = ("head", "lora", "frozen")


def check_adapters(value: str, key: str = "model.adapters") -> str:
    """``value`` when it is one of :data:`ADAPTERS`; a ``ValueError`` naming ``key`` otherwise."""
    if value not in ADAPTERS:
        raise ValueError(f"{key}={value!r} is invalid; valid: {', '.join(ADAPTERS)}")
    return value


def adapters_of_mode(mode: str, key: str = "model.mode") -> str:
    """The ``model.adapters`` of a legacy ``model.mode`` (:data:`LEGACY_MODEL_MODES`); a ``ValueError`` for
    another value."""
    if mode not in LEGACY_MODEL_MODES:
        raise ValueError(f"{key}={mode!r} is invalid; valid: {', '.join(LEGACY_MODEL_MODES)} (deprecated: use "
                         f"model.adapters={'|'.join(ADAPTERS)})")
    return LEGACY_MODEL_MODES[mode]


def resolve_adapters(adapters: str, mode: str | None, key: str = "model") -> str:
    """``model.adapters`` of a config that may also set the deprecated ``model.mode`` (with a
    ``DeprecationWarning``); a ``ValueError`` when the two disagree or either is invalid."""
    check_adapters(adapters, f"{key}.adapters")
    if mode is None:
        return adapters
    mapped = adapters_of_mode(mode, f"{key}.mode")
    warnings.warn(f"{key}.mode={mode} is deprecated: it is {key}.adapters={mapped}", DeprecationWarning, stacklevel=3)
    if adapters != "none" and adapters != mapped:
        raise ValueError(f"{key}.mode={mode} (deprecated: {key}.adapters={mapped}) contradicts "
                         f"{key}.adapters={adapters}; set {key}.adapters only")
    return mapped


def legacy_model_dict(model: dict[str, Any]) -> dict[str, Any]:
    """A saved model config (a checkpoint card's ``model``, a trainer state's ``config["model"]``) in today's
    words: a legacy ``mode`` becomes ``adapters`` (:data:`LEGACY_MODEL_MODES`); ``mode`` is dropped."""
    model = dict(model)
    mode = model.pop("mode", None)
    if mode is not None and "adapters" not in model:
        model["adapters"] = adapters_of_mode(mode)
    return model


def legacy_critic_dict(critic: dict[str, Any]) -> dict[str, Any]:
    """A saved critic config (a train checkpoint's ``config["critic"]``) in today's words: the MLP's
    deprecated ``frozen`` is dropped, ``frozen=true`` becoming ``mode=frozen``."""
    critic = dict(critic)
    if critic.pop("frozen", None):
        critic["mode"] = "frozen"
    return critic


def check_critic_mode(critic: str, mode: str, supported: Sequence[str]) -> str:
    """``mode`` when critic ``critic`` serves it (``supported``, a part of :data:`CRITIC_MODES`); a
    ``ValueError`` naming both otherwise."""
    if mode not in supported:
        why = "" if mode in CRITIC_MODES else f" (the modes: {', '.join(CRITIC_MODES)})"
        raise ValueError(f"critic.mode={mode!r} is invalid for critic={critic}; valid: {', '.join(supported)}{why}")
    return mode
