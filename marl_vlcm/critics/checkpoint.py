"""Pretrained-critic checkpoints: every helper that reads, writes or checks one, for every critic.

A checkpoint is a folder in the Hugging Face layout (``save_pretrained`` / ``from_pretrained``,
:class:`marl_vlcm.critics.pretrained.PretrainedCritic`). Loading one runs no code: tensors come from
safetensors, the rest from JSON, and a backbone is never loaded with ``trust_remote_code``.

- ``config.json``: the model's config and how it was trained, and ``"critic"``, the registered critic whose
  pretrained model it holds (:func:`checkpoint_critic`; folders written before that key are recognised by
  their layout, below);
- ``model.safetensors``: the tensors.

Two layouts of ``config.json``:

- the plain one (:func:`write_config`, every critic but the MA-VLCM, the MLP's from the start): the config's
  fields at the top level, beside ``"training"`` (the training record) and ``"critic"``;
- the MA-VLCM's card (:data:`FORMAT`, :func:`read_card`): ``"model"`` (the :class:`VlcmModelConfig`, the
  backbone pinned by ``backbone_revision``), the clip convention, horizon, gamma, target, training data and
  recipe at the top level, and the backbone's fingerprint. Its folder also holds ``adapter/`` (LoRA adapters as
  peft writes them, ``adapter_config.json`` + ``adapter_model.safetensors``, so that
  ``peft.PeftModel.from_pretrained(backbone, "adapter")`` loads them alone), ``tokenizer.json`` (a built-in
  tiny backbone's tokenizer, saved once and fingerprinted; loaded from here, never rebuilt) and a generated
  ``README.md`` model card. The backbone's own weights are never saved: they come from its hub id (at the
  pinned revision) or directory again.

Old words in old checkpoints are read with :mod:`marl_vlcm.critics.modes` (a card's ``model.mode`` is its
``model.adapters``). Training checkpoints (``marl-vlcm train``'s ``checkpoint.pt``, ``pretrain``'s
``trainer_state.pt``) are :mod:`marl_vlcm.checkpoint`'s, not this module's.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

CONFIG, WEIGHTS = "config.json", "model.safetensors"
ADAPTER, ADAPTER_WEIGHTS, TOKENIZER, MODEL_CARD = "adapter", "adapter_model.safetensors", "tokenizer.json", "README.md"
# the tensors of a checkpoint folder: its own, and (an MA-VLCM's) LoRA adapters as peft writes them
WEIGHT_FILES = (WEIGHTS, f"{ADAPTER}/{ADAPTER_WEIGHTS}")
# format 3: the graph reads team-size-invariant inputs (own node features, relative edge features); the
# graphs of formats 1-2 read the other agents from fixed observation slots and cannot be converted
FORMAT, FORMAT_VERSION = "marl-vlcm/ma-vlcm", 3
SLOT_INPUTS = ("its graph module reads the other agents from fixed observation slots (inputs that depend on the "
               "team size); this version reads per-agent own features and per-edge relative features: retrain it "
               "with `marl-vlcm pretrain`")
# what a plain config.json of the MLP held before it named its critic
MLP_KEYS = ("inputs", "hidden", "training")
# what a checkpoint's card must record for its clips to be cut as it was trained on (``save_pretrained`` of a
# bare MA-VLCM writes none of them; ``marl-vlcm pretrain`` writes all)
TRAINING_FIELDS = ("convention", "horizon", "gamma")
# card entries that describe the files rather than the training (not copied into a model's ``card``)
FILE_ENTRIES = ("format", "format_version", "model", "backbone_fingerprint", "critic")
# peft's key layout for the adapters of a PeftModel around the backbone (adapter name "default" dropped)
_MODEL_PREFIX, _PEFT_PREFIX, _ADAPTER_NAME = "backbone.model.", "base_model.model.", ".default"


class CheckpointVersionError(ValueError):
    """A checkpoint of another ``format_version`` than this code reads."""


# -- any critic ----------------------------------------------------------------------------------------------

def read_config(directory: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a checkpoint folder (a ``FileNotFoundError`` without one, a ``ValueError``
    naming a damaged one)."""
    from marl_vlcm.io import read_json

    path = Path(directory) / CONFIG
    if not path.is_file():
        raise FileNotFoundError(f"{directory}: not a pretrained-critic checkpoint (no {CONFIG})")
    config = read_json(path)
    if not isinstance(config, dict):
        raise ValueError(f"{path} is not a checkpoint config (a JSON object): the file is damaged or was edited")
    return config


def critic_of_config(config: dict[str, Any]) -> str | None:
    """The registered critic a checkpoint's ``config.json`` belongs to: its ``"critic"`` entry, or for folders
    written before it, ``vlcm`` (an MA-VLCM card, :data:`FORMAT`) or ``mlp`` (a plain config with the MLP's
    :data:`MLP_KEYS`); ``None`` when it says neither."""
    if isinstance(config.get("critic"), str):
        return config["critic"]
    if config.get("format") == FORMAT:
        return "vlcm"
    if set(MLP_KEYS) <= set(config):
        return "mlp"
    return None


def checkpoint_critic(directory: str | Path) -> str:
    """The registered critic whose pretrained model ``directory`` holds (:func:`critic_of_config`); a
    ``ValueError`` when its ``config.json`` names none."""
    critic = critic_of_config(read_config(directory))
    if critic is None:
        raise ValueError(f"{directory}/{CONFIG} names no critic (no \"critic\" entry, neither an MA-VLCM card nor "
                         "a pretrain-mlp config): not a checkpoint of marl-vlcm pretrain")
    return critic


def write_config(directory: str | Path, critic: str, config: dict[str, Any], training: dict[str, Any]) -> Path:
    """A plain ``config.json``: ``config``'s entries at the top level, ``"critic"`` and ``"training"``."""
    path = Path(directory) / CONFIG
    path.write_text(json.dumps({**config, "critic": critic, "training": training}, indent=1, default=str))
    return path


def write_weights(directory: str | Path, state: dict[str, Any]) -> Path:
    """``model.safetensors`` of ``state`` (written from Python: a failed write raises ``OSError``, where the
    Rust writer can fail silently on a full disk)."""
    from safetensors.torch import save

    path = Path(directory) / WEIGHTS
    path.write_bytes(save({k: v.detach().contiguous().cpu() for k, v in state.items()}, metadata={"format": "pt"}))
    return path


def read_weights(directory: str | Path) -> dict[str, Any]:
    """Every tensor of a checkpoint folder, named as in its model's ``state_dict`` (an MA-VLCM's adapters
    included): safetensors only, no code runs."""
    from marl_vlcm.io import read_safetensors

    directory = Path(directory)
    state = read_safetensors(directory / WEIGHTS)
    if (directory / ADAPTER / ADAPTER_WEIGHTS).is_file():
        state.update({model_key(k): v for k, v in read_safetensors(directory / ADAPTER / ADAPTER_WEIGHTS).items()})
    return state


def write_atomically(directory: str | Path, write: Callable[[Path], Any]) -> Path:
    """Run ``write(tmp)`` on a sibling temp directory, then rename it into ``directory`` (a checkpoint is
    never seen half written); a full disk raises an ``OSError(ENOSPC)`` naming ``directory``."""
    from marl_vlcm.io import is_no_space, no_space, remove_stale_temps

    directory = Path(directory)
    directory.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temps(directory.parent, directory.name)
    tmp = directory.with_name(f".{directory.name}.tmp{os.getpid()}")
    shutil.rmtree(tmp, ignore_errors=True)
    try:
        tmp.mkdir()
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


def check_files(directory: str | Path, what: str) -> None:
    """A ``FileNotFoundError`` naming the files of a plain checkpoint (``config.json``, ``model.safetensors``)
    that ``directory`` lacks (``what``: the kind of checkpoint expected, for the message)."""
    missing = [name for name in (CONFIG, WEIGHTS) if not (Path(directory) / name).is_file()]
    if missing:
        raise FileNotFoundError(f"{directory} is not {what}: missing {', '.join(missing)}")


def resolve(path_or_hub_id: str | Path, revision: str | None = None, **hub_kwargs: Any) -> Path:
    """A local checkpoint folder: the path itself, or the hub repository's snapshot at ``revision``
    (downloaded, or from the local cache with ``local_files_only=True`` or ``HF_HUB_OFFLINE=1``)."""
    if Path(path_or_hub_id).is_dir():
        return Path(path_or_hub_id)
    from huggingface_hub import snapshot_download

    return Path(snapshot_download(str(path_or_hub_id), revision=revision, **hub_kwargs))


# -- the MLP's plain config ---------------------------------------------------------------------------------

def read_checkpoint_config(directory: str | Path) -> dict[str, Any]:
    """The ``config.json`` of a ``pretrain critic=mlp`` (``pretrain-mlp``) checkpoint folder; a
    ``FileNotFoundError`` or ``ValueError`` names the folder and says what it is instead (an MA-VLCM
    checkpoint: ``critic=vlcm``)."""
    from marl_vlcm.io import read_json

    directory = Path(directory)
    check_files(directory, "a pretrain-mlp checkpoint")
    config = read_json(directory / CONFIG)
    if isinstance(config, dict) and config.get("format") == FORMAT:
        raise ValueError(f"critic.checkpoint={directory} is an MA-VLCM checkpoint (marl-vlcm pretrain), not a "
                         "pretrain-mlp one: use critic=vlcm for it, or give critic=mlp a marl-vlcm pretrain-mlp "
                         "checkpoint (<run_dir>/checkpoint)")
    if not isinstance(config, dict) or not set(MLP_KEYS) <= set(config):
        raise ValueError(f"critic.checkpoint={directory} is not a pretrain-mlp checkpoint: {directory / CONFIG} "
                         "lacks its architecture (inputs, hidden) and training record")
    return config


# -- the MA-VLCM's card --------------------------------------------------------------------------------------

def read_card(directory: str | Path) -> dict[str, Any]:
    """The ``config.json`` of an MA-VLCM checkpoint folder (the card), read without building the model.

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
        if isinstance(card, dict) and critic_of_config(card) == "mlp":
            raise ValueError(f"{directory} is a pretrain-mlp checkpoint, not an MA-VLCM one: use it with critic=mlp "
                             "critic.checkpoint=..., or give an MA-VLCM checkpoint "
                             "(<marl-vlcm pretrain run_dir>/checkpoint)")
    raise FileNotFoundError(f"{directory}: not an MA-VLCM checkpoint (no {CONFIG} of format {FORMAT!r})")


def card_adapters(card: dict[str, Any]) -> str:
    """The ``model.adapters`` of an MA-VLCM card (``model.mode`` in cards written before it)."""
    from marl_vlcm.critics.modes import legacy_model_dict

    return legacy_model_dict(card["model"]).get("adapters", "none")


def check_card(directory: str | Path, card: dict[str, Any]) -> dict[str, Any]:
    """``card`` when it records how the checkpoint was trained (:data:`TRAINING_FIELDS`); a ``ValueError``
    naming the missing fields otherwise."""
    missing = [key for key in TRAINING_FIELDS if key not in card]
    if missing:
        raise ValueError(f"{directory} records no {', '.join(missing)} in its {CONFIG}: a bare save_pretrained folder "
                         "does not say which clips its model reads; use a checkpoint written by marl-vlcm pretrain "
                         "(<run_dir>/checkpoint)")
    return card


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


def write_card(directory: str | Path, card: dict[str, Any]) -> None:
    """``config.json`` and the generated ``README.md`` of an MA-VLCM checkpoint."""
    directory = Path(directory)
    (directory / CONFIG).write_text(json.dumps(card, indent=1, sort_keys=True))
    write_model_card(directory, card)


def adapter_key(model_key: str) -> str:
    """peft's name (in ``adapter/``) of an adapter tensor named ``model_key`` in the model's ``state_dict``."""
    return _PEFT_PREFIX + model_key[len(_MODEL_PREFIX):].replace(_ADAPTER_NAME + ".", ".")


def model_key(adapter_key: str) -> str:
    """The model's ``state_dict`` name of an adapter tensor peft saved as ``adapter_key``."""
    key = _MODEL_PREFIX + adapter_key[len(_PEFT_PREFIX):]
    for part in ("lora_A", "lora_B", "lora_embedding_A", "lora_embedding_B", "lora_magnitude_vector"):
        key = key.replace(f".{part}.", f".{part}{_ADAPTER_NAME}.")
    return key


def write_tensors(directory: str | Path, state: dict[str, Any], lora_config=None) -> None:
    """``model.safetensors`` (every tensor but the adapters) and, given the adapters' peft ``lora_config``,
    ``adapter/`` (``adapter_config.json`` + ``adapter_model.safetensors``) in ``directory``."""
    from safetensors.torch import save

    directory = Path(directory)
    directory.mkdir(parents=True, exist_ok=True)
    state = {k: v.detach().contiguous().cpu() for k, v in state.items()}
    adapters = {adapter_key(k): v for k, v in state.items() if "lora_" in k}
    write_weights(directory, {k: v for k, v in state.items() if "lora_" not in k})
    if adapters:
        if lora_config is None:
            raise ValueError(f"{len(adapters)} adapter tensors to save but no lora_config describes them")
        lora_config.save_pretrained(str(directory / ADAPTER))
        (directory / ADAPTER / ADAPTER_WEIGHTS).write_bytes(save(adapters, metadata={"format": "pt"}))


load_trainable_state = read_weights  # the MA-VLCM's name for it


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


def checkpoint_tokenizer(directory: str | Path, card: dict[str, Any] | None = None, *, pad_token: str = "<|pad|>",
                         unk_token: str = "<|unk|>"):
    """The tokenizer saved with an MA-VLCM checkpoint (``None`` when it has none: a downloaded backbone brings
    its own), after checking its fingerprint against ``config.json``; ``pad_token`` / ``unk_token``: the
    built-in tiny backbones' (the only ones whose tokenizer is saved)."""
    path = Path(directory) / TOKENIZER
    if not path.is_file():
        return None
    from transformers import PreTrainedTokenizerFast

    tokenizer = PreTrainedTokenizerFast(tokenizer_file=str(path), pad_token=pad_token, unk_token=unk_token)
    expected = (card or read_card(directory))["backbone_fingerprint"].get("tokenizer_sha256")
    if tokenizer_fingerprint(tokenizer) != expected:
        raise ValueError(f"{path} does not match the fingerprint in {CONFIG} ({expected}): the file was changed")
    return tokenizer


def _datasets(data: dict[str, Any]) -> str:
    """The training datasets of a card, each with the sha256 of the manifest it was trained on (when recorded)."""
    hashes = data.get("manifest_sha256", {})
    named = [f"{d} (manifest sha256 {hashes[d]})" if d in hashes else d for d in data.get("train", [])]
    named += [f"{d} (manifest sha256 {h})" for d, h in hashes.items() if d not in data.get("train", [])]
    return ", ".join(named)


def write_model_card(directory: str | Path, config: dict[str, Any], evaluation: str | None = None) -> Path:
    """``README.md`` of an MA-VLCM checkpoint: backbone and revision, training data, recipe and, when given or
    already in the card, the value-estimation table (Table II)."""
    directory = Path(directory)
    model = config["model"]
    adapters = card_adapters(config)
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
              f"- adapters: `{adapters}`" + (f" (LoRA r={model['lora_rank']}, alpha={model['lora_alpha']}; "
                                             "in `adapter/`)" if adapters == "lora" else ""),
              "- graph module: "
              f"{'GATv2, width ' + str(model['gat_hidden']) if model.get('graph', True) else 'none (ablation)'}",
              f"- clips: {config.get('convention', '?')} convention, horizon {config.get('horizon', '?')}, gamma "
              f"{config.get('gamma', '?')}, actions {config.get('actions', '?')}"]
    for role, part in config.get("pretrained_parts", {}).items():  # the modular backbone's frozen parts
        files = ", ".join(f"`{path}` sha256 `{digest}`" for path, digest in part["sha256"].items())
        lines.append(f"- {role}: {part['source']}, frozen, from the package `{part['package']}` {part['version']} "
                     f"({part['licence']}): {files}")
    if model.get("film"):
        lines.append("- FiLM: the prompt scales and shifts the visual tokens")
    lines += ["",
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
