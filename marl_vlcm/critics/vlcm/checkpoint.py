"""The files of an MA-VLCM checkpoint in the Hugging Face layout: the low-level readers and writers that
:meth:`VisionLanguageCritic.save_pretrained <marl_vlcm.critics.vlcm.model.VisionLanguageCritic>` and
``from_pretrained`` (in :mod:`marl_vlcm.critics.vlcm.model`) build on. This module knows the files, never
the model class: it reads and writes tensors, JSON and the model card.

A checkpoint folder holds

- ``config.json``: the model config (with the backbone pinned by ``backbone_revision``), the clip
  convention, horizon, gamma, training data and recipe, and the backbone's fingerprint;
- ``model.safetensors``: the trainable tensors other than adapters (graph, projection, embeddings, heads,
  value and input statistics);
- ``adapter/``: in ``lora`` mode, the LoRA adapters as peft writes them (``adapter_config.json`` +
  ``adapter_model.safetensors``), so ``peft.PeftModel.from_pretrained(backbone, "adapter")`` loads them alone;
- ``tokenizer.json``: the tiny backbone's tokenizer, saved once and fingerprinted in ``config.json`` (it is
  loaded from here, never rebuilt, so a change to the worlds cannot change a saved model);
- ``README.md``: a generated model card.

The backbone's own weights are never saved: they come from its hub id (at the pinned revision) or
directory again. Loading runs no code (safetensors and JSON only). The card (``config.json``) is read by
:func:`marl_vlcm.hub.read_card`.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from marl_vlcm.critics.vlcm.backbones import SPECIAL_TOKENS
from marl_vlcm.critics.vlcm.config import VlcmModelConfig
from marl_vlcm.hub import CONFIG, read_card
from marl_vlcm.io import is_no_space, no_space, remove_stale_temps

WEIGHTS, ADAPTER, TOKENIZER, MODEL_CARD = "model.safetensors", "adapter", "tokenizer.json", "README.md"
ADAPTER_WEIGHTS = "adapter_model.safetensors"
# peft's key layout for the adapters of a PeftModel around the backbone (adapter name "default" dropped)
_MODEL_PREFIX, _PEFT_PREFIX, _ADAPTER_NAME = "backbone.model.", "base_model.model.", ".default"
# card entries that describe the files rather than the training (not copied into ``model.card``)
FILE_ENTRIES = ("format", "format_version", "model", "backbone_fingerprint")


def tokenizer_fingerprint(tokenizer) -> str:
    """sha256 of a fast tokenizer's serialised ``tokenizer.json``: equal tokenizers, equal fingerprints."""
    return hashlib.sha256(tokenizer.backend_tokenizer.to_str().encode()).hexdigest()


def backbone_fingerprint(backbone) -> dict[str, Any]:
    """What must match between the backbone a checkpoint was trained on and the one it is loaded into."""
    config = backbone.model.config
    return {"name": backbone.name, "model_type": config.model_type, "hidden_size": backbone.hidden_size,
            "vocab_size": int(config.text_config.vocab_size), "layers": int(config.text_config.num_hidden_layers),
            "tokenizer_sha256": tokenizer_fingerprint(backbone.tokenizer),
            "image_size": int(config.vision_config.image_size), "patch_size": int(config.vision_config.patch_size)}


def check_fingerprint(directory: str | Path, card: dict[str, Any], backbone) -> None:
    """Raise ``ValueError`` when ``backbone`` is not the one the checkpoint in ``directory`` was trained on."""
    found, saved = backbone_fingerprint(backbone), card["backbone_fingerprint"]
    # cards written before the vision tower's image and patch size were recorded leave them unchecked
    checked = {k: v for k, v in found.items() if k != "name" and k in saved}
    if checked != {k: v for k, v in saved.items() if k != "name"}:
        raise ValueError(f"checkpoint {directory} was trained on backbone {saved}, not on {found}")


def adapter_key(model_key: str) -> str:
    """peft's name (in ``adapter/``) of an adapter tensor named ``model_key`` in the model's ``state_dict``."""
    return _PEFT_PREFIX + model_key[len(_MODEL_PREFIX):].replace(_ADAPTER_NAME + ".", ".")


def model_key(adapter_key: str) -> str:
    """The model's ``state_dict`` name of an adapter tensor peft saved as ``adapter_key``."""
    key = _MODEL_PREFIX + adapter_key[len(_PEFT_PREFIX):]
    for part in ("lora_A", "lora_B", "lora_embedding_A", "lora_embedding_B", "lora_magnitude_vector"):
        key = key.replace(f".{part}.", f".{part}{_ADAPTER_NAME}.")
    return key


def write_tensors(directory: str | Path, state: dict[str, torch.Tensor], lora_config=None) -> None:
    """``model.safetensors`` (every tensor but the adapters) and, given the adapters' peft ``lora_config``,
    ``adapter/`` (``adapter_config.json`` + ``adapter_model.safetensors``) in ``directory``."""
    from safetensors.torch import save

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    adapters = {adapter_key(k): v for k, v in state.items() if "lora_" in k}
    # bytes written from Python: a failed write raises OSError (the Rust writer can fail silently on a full disk)
    (directory / WEIGHTS).write_bytes(save({k: v for k, v in state.items() if "lora_" not in k},
                                           metadata={"format": "pt"}))
    if adapters:
        if lora_config is None:
            raise ValueError(f"{len(adapters)} adapter tensors to save but no lora_config describes them")
        lora_config.save_pretrained(str(directory / ADAPTER))
        (directory / ADAPTER / ADAPTER_WEIGHTS).write_bytes(save(adapters, metadata={"format": "pt"}))


def write_card(directory: str | Path, card: dict[str, Any]) -> None:
    """``config.json`` and the generated ``README.md`` of a checkpoint."""
    directory = Path(directory)
    (directory / CONFIG).write_text(json.dumps(card, indent=1, sort_keys=True))
    write_model_card(directory, card)


def write_atomically(directory: str | Path, write: Callable[[Path], Any]) -> Path:
    """Run ``write(tmp)`` on a sibling temp directory, then rename it into ``directory`` (a checkpoint is
    never seen half written); a full disk raises an ``OSError(ENOSPC)`` naming ``directory``."""
    directory = Path(directory)
    remove_stale_temps(directory.parent, directory.name)
    tmp = directory.with_name(f".{directory.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        write(tmp)
    except Exception as exc:
        shutil.rmtree(tmp, ignore_errors=True)
        if is_no_space(exc):
            raise no_space(directory, exc) from exc
        raise
    old = directory.with_name(f".{directory.name}.old{os.getpid()}")
    if directory.exists():
        os.replace(directory, old)
    os.replace(tmp, directory)
    shutil.rmtree(old, ignore_errors=True)
    return directory


def model_config(card: dict[str, Any], **overrides: Any) -> VlcmModelConfig:
    """The :class:`VlcmModelConfig` of a checkpoint card (cards written before ``time_left`` or
    ``input_norm`` existed describe models without them)."""
    return VlcmModelConfig(**{"time_left": False, "input_norm": False, **card["model"], **overrides})


def checkpoint_tokenizer(directory: str | Path, card: dict[str, Any] | None = None):
    """The tokenizer saved with a checkpoint (``None`` when it has none: a downloaded backbone brings its own),
    after checking its fingerprint against ``config.json``."""
    path = Path(directory) / TOKENIZER
    if not path.is_file():
        return None
    from transformers import PreTrainedTokenizerFast

    tokenizer = PreTrainedTokenizerFast(tokenizer_file=str(path), pad_token=SPECIAL_TOKENS[0],
                                        unk_token=SPECIAL_TOKENS[1])
    expected = (card or read_card(directory))["backbone_fingerprint"].get("tokenizer_sha256")
    if tokenizer_fingerprint(tokenizer) != expected:
        raise ValueError(f"{path} does not match the fingerprint in {CONFIG} ({expected}): the file was changed")
    return tokenizer


def load_trainable_state(directory: str | Path) -> dict[str, torch.Tensor]:
    """Every saved tensor of a checkpoint, named as in the model's ``state_dict`` (adapters included)."""
    from marl_vlcm.io import read_safetensors

    directory = Path(directory)
    state = read_safetensors(directory / WEIGHTS)
    if (directory / ADAPTER / ADAPTER_WEIGHTS).is_file():
        state.update({model_key(k): v for k, v in read_safetensors(directory / ADAPTER / ADAPTER_WEIGHTS).items()})
    return state


def _datasets(data: dict[str, Any]) -> str:
    """The training datasets of a card, each with the sha256 of the manifest it was trained on (when recorded)."""
    hashes = data.get("manifest_sha256", {})
    named = [f"{d} (manifest sha256 {hashes[d]})" if d in hashes else d for d in data.get("train", [])]
    named += [f"{d} (manifest sha256 {h})" for d, h in hashes.items() if d not in data.get("train", [])]
    return ", ".join(named)


def write_model_card(directory: str | Path, config: dict[str, Any], evaluation: str | None = None) -> Path:
    """``README.md`` of a checkpoint: backbone and revision, training data, recipe and, when given or
    already in the card, the value-estimation table (Table II)."""
    directory = Path(directory)
    model = config["model"]
    if evaluation is None and (directory / MODEL_CARD).is_file():
        old = (directory / MODEL_CARD).read_text()
        evaluation = (old.split("## Evaluation\n\n", 1)[1].split("\n## ", 1)[0].strip()
                      if "## Evaluation\n\n" in old else None)
    base = model["backbone"] if "/" in model["backbone"] and not Path(model["backbone"]).exists() else None
    recipe = config.get("recipe", {})
    lines = ["---", "library_name: marl-vlcm", "tags: [ma-vlcm, multi-agent-reinforcement-learning, value-function]"]
    lines += [f"base_model: {base}"] if base else []
    lines += ["---", "", "# MA-VLCM critic", "",
              "A multi-agent vision-language critic (marl-vlcm): it reads a bird's-eye-view clip of a team, the task "
              "prompt and graph-attention tokens of the agents' states, and predicts the team's discounted return.", "",
              "## Model", "",
              f"- backbone: `{model['backbone']}`, revision "
              f"`{model.get('backbone_revision') or 'none (built in code or a local folder)'}`",
              f"- mode: `{model['mode']}`" + (f" (LoRA r={model['lora_rank']}, alpha={model['lora_alpha']}; "
                                              "adapters in "
                                              "`adapter/`)" if model["mode"] == "lora" else ""),
              "- graph module: "
              f"{'GATv2, width ' + str(model['gat_hidden']) if model.get('graph', True) else 'none (ablation)'}",
              f"- clips: {config.get('convention', '?')} convention, horizon {config.get('horizon', '?')}, gamma "
              f"{config.get('gamma', '?')}, actions {config.get('actions', '?')}", "",
              "## Training data", "",
              f"- worlds: {', '.join(config.get('worlds', [])) or 'not recorded'}",
              f"- datasets: {_datasets(config.get('data', {})) or 'not recorded'}"
              + (f"; calibration: {', '.join(config['data']['calibration'])}"
                 if config.get("data", {}).get("calibration") else ""),
              "", "## Recipe", "",
              f"- steps: {config.get('step', '?')}; target: {config.get('target', '?')}; interval coverage: "
              f"{config.get('coverage', '?')}"]
    lines += [f"- {key}: {value}" for key, value in sorted(recipe.items())]
    lines += ["", "## Usage", "", "```python", "from marl_vlcm.critics.vlcm.model import VisionLanguageCritic", "",
              "critic = VisionLanguageCritic.from_pretrained(\"<this folder or hub id>\")", "```", ""]
    if evaluation:
        lines += ["## Evaluation", "", evaluation.strip(), ""]
    path = directory / MODEL_CARD
    path.write_text("\n".join(lines))
    return path
