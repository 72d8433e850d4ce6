"""Vision-language backbones of the MA-VLCM, loaded through ``transformers`` from a hub id or a directory.

``tiny`` is an ``LlavaOnevisionForConditionalGeneration`` built from a small config with random weights
and an offline BPE tokenizer trained on a fixed corpus of the worlds' prompts (``tiny_corpus.txt``) (the default
on CPU and in tests);
:func:`save_tiny` writes it with ``save_pretrained`` so it loads through the same path as a hub id.
The VLCM reads three things from a backbone: per-frame visual tokens (computed once per frame and
reusable), text embeddings and the language model's last hidden states for ``inputs_embeds``.
No torchvision: frames are resized and normalised in torch with the checkpoint's preprocessor mean/std.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

SUPPORTED_TYPES = ("llava_onevision", "llava_next_video")


@dataclass(frozen=True)
class BackboneSpec:
    """A named backbone: where it loads from and what its frames look like."""

    source: str | None  # hub id, or None for the in-memory tiny model
    description: str


BACKBONES: dict[str, BackboneSpec] = {
    "tiny": BackboneSpec(None, "random LLaVA-OneVision architecture, 64 px, 8 px patches, 16 tokens/frame, 2+2 layers"),
    "tiny-4tok": BackboneSpec(None, "tiny with 16 px patches: 64 px, 4 tokens/frame, 2+2 layers"),
    "llava-onevision-0.5b": BackboneSpec("llava-hf/llava-onevision-qwen2-0.5b-ov-hf",
                                         "LLaVA-OneVision-Qwen2-0.5B: 384 px, 196 tokens/frame"),
    "llava-next-video-7b": BackboneSpec("llava-hf/LLaVA-NeXT-Video-7B-32K-hf", "LLaVA-NeXT-Video-7B: 144 tokens/frame"),
}
TINY_IMAGE = 64
# the patch side of each built (``source=None``) backbone: 8 px patches pooled 2x2 give 16 tokens per frame,
# 16 px patches 4 (a quarter of the vision tower's tokens, and 5 LM tokens per step instead of 17)
TINY_PATCH = {"tiny": 8, "tiny-4tok": 16}
SPECIAL_TOKENS = ("<|pad|>", "<|unk|>", "<image>", "<video>", "<obs>")


TINY_CORPUS = Path(__file__).with_name("tiny_corpus.txt")


def tiny_corpus() -> list[str]:
    """The tiny tokenizer's training text: the prompts in the fixed ``tiny_corpus.txt`` shipped with the
    package, one per line (written once from the worlds' prompts by ``tools/make_tiny_corpus.py``), so
    the tokenizer never depends on the worlds as they are when it is built."""
    return TINY_CORPUS.read_text(encoding="utf-8").splitlines()


def tiny_corpus_sha256() -> str:
    """Fingerprint of the tiny tokenizer's corpus (recorded in checkpoint cards)."""
    import hashlib

    return hashlib.sha256(TINY_CORPUS.read_bytes()).hexdigest()


def tiny_tokenizer():
    """A byte-level BPE tokenizer trained offline on :func:`tiny_corpus` (deterministic)."""
    from tokenizers import Tokenizer, decoders, models, pre_tokenizers, trainers
    from transformers import PreTrainedTokenizerFast

    tokenizer = Tokenizer(models.BPE(unk_token="<|unk|>"))
    tokenizer.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tokenizer.decoder = decoders.ByteLevel()
    trainer = trainers.BpeTrainer(vocab_size=640, special_tokens=list(SPECIAL_TOKENS), show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())
    tokenizer.train_from_iterator(tiny_corpus(), trainer)
    return PreTrainedTokenizerFast(tokenizer_object=tokenizer, pad_token="<|pad|>", unk_token="<|unk|>")


def is_built(name: str) -> bool:
    """Whether backbone ``name`` is built in code from a config (a ``tiny`` one), not loaded from a source."""
    return name in BACKBONES and BACKBONES[name].source is None


def tiny_config(vocab_size: int, patch: int = TINY_PATCH["tiny"]):
    """The tiny LLaVA-OneVision config: SigLIP 64 px / ``patch`` px patches (16 tokens per frame after 2x2
    pooling at 8 px, 4 at 16 px), Qwen2 with 64 hidden units, 2 layers each."""
    from transformers import LlavaOnevisionConfig, Qwen2Config, SiglipVisionConfig

    vision = SiglipVisionConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=2,
                                image_size=TINY_IMAGE, patch_size=patch)
    text = Qwen2Config(vocab_size=vocab_size, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
                       num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=8192,
                       tie_word_embeddings=True)
    return LlavaOnevisionConfig(vision_config=vision, text_config=text,
                                image_token_index=SPECIAL_TOKENS.index("<image>"),
                                video_token_index=SPECIAL_TOKENS.index("<video>"), vision_feature_layer=-1,
                                vision_feature_select_strategy="full", image_grid_pinpoints=[[TINY_IMAGE, TINY_IMAGE]])


def save_tiny(directory: str | Path, seed: int = 0, name: str = "tiny") -> Path:
    """Write the tiny backbone ``name`` (random weights from ``seed``), its tokenizer and preprocessor config
    to ``directory``, as ``from_pretrained`` expects."""
    from transformers import LlavaOnevisionForConditionalGeneration

    directory = Path(directory)
    tokenizer = tiny_tokenizer()
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = LlavaOnevisionForConditionalGeneration(tiny_config(len(tokenizer), TINY_PATCH[name]))
    model.save_pretrained(directory)
    tokenizer.save_pretrained(directory)
    (directory / "preprocessor_config.json").write_text(json.dumps(
        {"image_mean": [0.5, 0.5, 0.5], "image_std": [0.5, 0.5, 0.5],
         "size": {"height": TINY_IMAGE, "width": TINY_IMAGE}}))
    return directory


def reference_config(name: str, layers: int | None = None):
    """The published architecture of a registered real backbone as a ``transformers`` config, built
    in code so that it can be timed without downloading anything (``layers``: fewer layers in both
    towers, for smoke runs). ``llava-onevision-0.5b``: SigLIP-so400m at 384 px (26 layers, 729 patches
    pooled to 196 tokens per video frame) and Qwen2-0.5B, 893.7M parameters."""
    from transformers import LlavaOnevisionConfig, Qwen2Config, SiglipVisionConfig

    if name != "llava-onevision-0.5b":
        raise ValueError(f"no reference config for backbone {name!r}; valid: llava-onevision-0.5b")
    vision = SiglipVisionConfig(hidden_size=1152, intermediate_size=4304, num_hidden_layers=layers or 26,
                                num_attention_heads=16, image_size=384, patch_size=14, vision_use_head=False)
    text = Qwen2Config(vocab_size=152000, hidden_size=896, intermediate_size=4864, num_hidden_layers=layers or 24,
                       num_attention_heads=14, num_key_value_heads=2, max_position_embeddings=32768,
                       rope_theta=1000000.0, rms_norm_eps=1e-6, tie_word_embeddings=True)
    return LlavaOnevisionConfig(vision_config=vision, text_config=text, image_token_index=151646,
                                video_token_index=151647, vision_feature_layer=-1,
                                vision_feature_select_strategy="full", vision_aspect_ratio="anyres_max_9",
                                tie_word_embeddings=True)


def reference_backbone(name: str, dtype: torch.dtype = torch.bfloat16, device: str | torch.device = "cpu",
                       layers: int | None = None, attn_implementation: str = "sdpa") -> "Backbone":
    """A real backbone's architecture (:func:`reference_config`) with random weights on ``device`` and
    the tiny offline tokenizer (prompts only need ids inside the vocabulary): for timing, not values."""
    from transformers import LlavaOnevisionForConditionalGeneration

    config = reference_config(name, layers)
    config._attn_implementation = attn_implementation
    config.text_config._attn_implementation = config.vision_config._attn_implementation = attn_implementation
    with torch.device(device):
        model = LlavaOnevisionForConditionalGeneration(config).to(dtype)
    preprocessor = {"image_mean": [0.5] * 3, "image_std": [0.5] * 3, "size": {"height": 384, "width": 384}}
    return Backbone(model, tiny_tokenizer(), preprocessor, name)


def _preprocessor(source: str, local_only: bool, revision: str | None = None) -> dict[str, Any]:
    from transformers.utils import cached_file

    for name in ("video_preprocessor_config.json", "preprocessor_config.json"):
        path = cached_file(source, name, local_files_only=local_only, revision=revision,
                           _raise_exceptions_for_missing_entries=False)
        if path:
            return json.loads(Path(path).read_text())
    raise FileNotFoundError(f"{source}: no preprocessor_config.json (needed for the image mean/std)")


class Backbone(nn.Module):
    """A LLaVA-style VLM seen as: ``frame_tokens``, ``embed`` and ``hidden_states``.

    Attributes:
        model: the ``transformers`` model (``LlavaOnevision...`` or ``LlavaNextVideo...``).
        tokenizer: its tokenizer.
        image_size: frame side the vision tower expects; ``mean``/``std``: its normalisation.
        hidden_size: width of the language model.
    """

    def __init__(self, model: nn.Module, tokenizer: Any, preprocessor: dict[str, Any], name: str) -> None:
        super().__init__()
        self.model, self.tokenizer, self.name = model, tokenizer, name
        self.model_type = model.config.model_type
        size = preprocessor.get("size", {})
        vision = model.config.vision_config
        self.image_size = int(size.get("height", size.get("shortest_edge", vision.image_size)))
        self.register_buffer("mean", torch.tensor(preprocessor["image_mean"]).view(3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(preprocessor["image_std"]).view(3, 1, 1), persistent=False)
        self.hidden_size = int(model.config.text_config.hidden_size)
        # the visual tokens are the vision tower's hidden states (``get_video_features``): a SigLIP pooling
        # head (the tiny config keeps SigLIP's default one) would run on every frame for an output nobody reads
        tower = model.model.vision_tower
        if getattr(tower, "use_head", False):
            tower.use_head = False
        self.max_positions = int(model.config.text_config.max_position_embeddings)

    @property
    def language_model(self) -> nn.Module:
        return self.model.model.language_model

    def preprocess(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, 3, h, w)`` uint8 -> normalised float at the vision tower's size (bilinear, antialiased)."""
        # contiguous first (frames often arrive as a channels-last view): elementwise ops on that layout ran
        # 2-3x slower; then the same ops as ``(x / 255 - mean) / std``, in place
        x = frames.contiguous().float().div_(255.0)
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", antialias=True,
                              align_corners=False)
        return x.sub_(self.mean).div_(self.std).to(self.dtype)

    @property
    def dtype(self) -> torch.dtype:
        return self.model.dtype

    def frame_tokens(self, frames: torch.Tensor) -> torch.Tensor:
        """``(N, 3, h, w)`` uint8 frames -> ``(N, k, hidden)`` visual tokens, one frame at a time through
        the model's own video path (vision tower, projector, pooling); OneVision's per-video newline
        token is dropped (the VLCM separates frames with its ``<OBS>_t`` tokens instead)."""
        pixels = self.preprocess(frames)[:, None]
        tokens = self.model.model.get_video_features(pixel_values_videos=pixels).pooler_output
        if isinstance(tokens, (list, tuple)):
            tokens = torch.stack(list(tokens))
        if self.model_type == "llava_onevision":
            tokens = tokens[:, :-1]
        return tokens.reshape(frames.shape[0], -1, self.hidden_size)

    def embed(self, input_ids: torch.Tensor) -> torch.Tensor:
        return self.model.get_input_embeddings()(input_ids)

    def hidden_states(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None = None,
                      position_ids: torch.Tensor | None = None) -> torch.Tensor:
        """Last hidden states ``(B, L, hidden)`` of the causal language model (no cache, no logits)."""
        out = self.language_model(inputs_embeds=inputs_embeds, attention_mask=attention_mask,
                                  position_ids=position_ids, use_cache=False)
        return out.last_hidden_state

    def hidden_states_at(self, inputs_embeds: torch.Tensor, attention_mask: torch.Tensor | None,
                         position_ids: torch.Tensor | None, positions: torch.Tensor,
                         keep_layer: int | None = None) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Last hidden states ``(B, L, hidden)`` at ``positions`` ``(B, L)`` only: :meth:`hidden_states`
        gathered there, computed with less work where it can be. A batch without padding on a
        Qwen2/Llama-style LM runs all layers but the last as the model does, and the last one with
        queries at ``positions`` only (its keys and values still cover every token): the MA-VLCM reads
        one token in 17 of the tiny backbone, so that layer's attention rows, output projection and MLP
        cost a seventeenth. Equal to the full forward up to float error.

        ``keep_layer``: also return the hidden states ``(B, S, hidden)`` entering layer ``keep_layer``
        (``0``: the input embeddings), from which :meth:`hidden_states_from` recomputes the layers above."""
        if not self._last_layer_at_positions(attention_mask):
            if keep_layer is None:
                hidden = self.hidden_states(inputs_embeds, attention_mask, position_ids)
                return torch.gather(hidden, 1, positions[..., None].expand(-1, -1, hidden.shape[-1]))
            out = self.language_model(inputs_embeds=inputs_embeds, attention_mask=attention_mask,
                                      position_ids=position_ids, use_cache=False, output_hidden_states=True)
            hidden = out.last_hidden_state
            return (torch.gather(hidden, 1, positions[..., None].expand(-1, -1, hidden.shape[-1])),
                    out.hidden_states[keep_layer])
        return self._layers_at_positions(inputs_embeds, position_ids, positions, 0, keep_layer)

    def hidden_states_from(self, hidden: torch.Tensor, positions: torch.Tensor, start: int,
                           padding: torch.Tensor | None = None) -> torch.Tensor:
        """:meth:`hidden_states_at` from the hidden states ``(B, S, hidden)`` entering layer ``start`` (kept by
        ``keep_layer``): layers ``start..`` only, on a Qwen2/Llama-style LM with SDPA attention (a
        ``ValueError`` otherwise). ``padding``: ``(B,)`` pad tokens on the left of each row (masked out as
        keys, positions counted from each row's first real token), so rows of several prompt lengths go
        in one batch."""
        if not self._last_layer_at_positions(None):
            raise ValueError(f"recomputing the top layers of backbone {self.name!r} needs a Qwen2/Llama-style LM with "
                             f"attn_implementation='sdpa' (this one: "
                             f"{self.language_model.config._attn_implementation!r}, "
                             f"{type(self.language_model.layers[-1].self_attn).__name__})")
        position_ids, real = None, None
        if padding is not None and bool(padding.any()):
            index = torch.arange(hidden.shape[1], device=hidden.device)[None]
            position_ids, real = (index - padding[:, None]).clamp(min=0), index >= padding[:, None]
        return self._layers_at_positions(hidden, position_ids, positions, start, None, real)

    def _layers_at_positions(self, x: torch.Tensor, position_ids: torch.Tensor | None, positions: torch.Tensor,
                             start: int, keep_layer: int | None, real: torch.Tensor | None = None
                             ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """Layers ``start..`` of the LM on the hidden states ``x`` entering layer ``start``, the last one at
        ``positions`` only, then the final norm (:meth:`hidden_states_at`'s short path). ``real``: ``(B, S)``
        the tokens that are not left padding (``None``: all)."""
        lm = self.language_model
        if position_ids is None:
            position_ids = torch.arange(x.shape[1], device=x.device).expand(x.shape[0], -1)
        cos, sin = lm.rotary_emb(x, position_ids)
        kept = x if keep_layer == start else None
        length = x.shape[1]
        mask = None  # SDPA's causal kernel, as the model runs an unpadded batch
        if real is not None:  # causal over the real keys; a pad token sees itself only (no empty softmax row)
            steps = torch.arange(length, device=x.device)
            causal = steps[None, :] <= steps[:, None]
            mask = ((causal[None] & real[:, None, :]) | torch.eye(length, dtype=torch.bool, device=x.device))[:, None]
        for index in range(start, len(lm.layers) - 1):
            x = lm.layers[index](x, attention_mask=mask, position_ids=position_ids, position_embeddings=(cos, sin))
            if keep_layer == index + 1:
                kept = x
        last = lm.layers[-1]
        attn = last.self_attn
        rotate = sys.modules[type(attn).__module__].apply_rotary_pos_emb
        b = x.shape[0]
        normed = last.input_layernorm(x)
        heads = lambda t: t.view(*t.shape[:2], -1, attn.head_dim).transpose(1, 2)  # noqa: E731
        pick = lambda t: torch.gather(t, 1, positions[..., None].expand(-1, -1, t.shape[-1]))  # noqa: E731
        key, value = heads(attn.k_proj(normed)), heads(attn.v_proj(normed))
        query = heads(attn.q_proj(pick(normed)))
        query = rotate(query, query, pick(cos), pick(sin))[0]
        key = rotate(key, key, cos, sin)[1]
        causal = torch.arange(length, device=x.device) <= positions[..., None]  # (B, L, S): keys up to each query
        if real is not None:
            causal = causal & real[:, None, :]
        out = F.scaled_dot_product_attention(query, key, value, attn_mask=causal[:, None], scale=attn.scaling,
                                             enable_gqa=query.shape[1] != key.shape[1])
        hidden = pick(x) + attn.o_proj(out.transpose(1, 2).reshape(b, positions.shape[1], -1))
        hidden = hidden + last.mlp(last.post_attention_layernorm(hidden))
        hidden = lm.norm(hidden)
        return hidden if keep_layer is None else (hidden, kept)

    def _last_layer_at_positions(self, attention_mask: torch.Tensor | None) -> bool:
        """Whether :meth:`hidden_states_at` may take its short path: no padding, and an LM whose layers
        it knows (pre-norm decoder layers with ``self_attn.{q,k,v,o}_proj``, full attention)."""
        if attention_mask is not None and not bool(attention_mask.all()):
            return False
        lm = self.language_model
        config = lm.config
        return (type(lm.layers[-1].self_attn).__name__ in ("Qwen2Attention", "LlamaAttention", "MistralAttention")
                and config._attn_implementation == "sdpa"  # a None mask is causal there (SDPA's is_causal)
                and getattr(lm.layers[-1].self_attn, "sliding_window", None) is None
                and set(getattr(config, "layer_types", None) or ["full_attention"]) == {"full_attention"}
                and len(lm.layers) == config.num_hidden_layers)


def looks_like_path(name: str) -> bool:
    """Whether ``name`` is meant as a directory rather than a hub id (``org/name``)."""
    return name.startswith(("/", "./", "../", "~")) or name.count("/") > 1 or name in (".", "..") or "\\" in name


def check_backbone(name_or_path: str) -> str:
    """The ``from_pretrained`` source of a backbone name, hub id or directory; a ``ValueError`` names the
    value and the valid choices (a path that does not exist is not sent to the hub as an id)."""
    source = BACKBONES[name_or_path].source if name_or_path in BACKBONES else name_or_path
    if source is None or Path(source).expanduser().is_dir():
        return source if source is None else str(Path(source).expanduser())
    valid = f"valid: {', '.join(BACKBONES)}, a hub id (org/name) or a directory"
    if looks_like_path(source) or Path(source).exists():
        raise ValueError(f"model.backbone={name_or_path!r} is invalid: no directory {source} exists; {valid}")
    if "/" not in source:
        raise ValueError(f"unknown backbone {name_or_path!r}; {valid}")
    from huggingface_hub.utils import HFValidationError, validate_repo_id

    try:
        validate_repo_id(source)
    except HFValidationError as exc:
        raise ValueError(f"model.backbone={name_or_path!r} is invalid: neither a directory nor a hub id ({exc}); "
                         f"{valid}") from exc
    return source


def _without_custom_code(load, refusal: str):
    """``load()``; transformers' refusal of a folder's own code (under ``trust_remote_code=False``) becomes a
    ``ValueError`` saying ``refusal``."""
    try:
        return load()
    except ValueError as exc:
        if "custom code" not in str(exc) and "trust_remote_code" not in str(exc):
            raise
        raise ValueError(refusal) from exc


def load_backbone(name_or_path: str, dtype: torch.dtype = torch.float32, attn_implementation: str = "sdpa",
                  local_only: bool = False, revision: str | None = None, tokenizer: Any = None) -> Backbone:
    """A backbone by registered name (``tiny``, ``tiny-4tok``, ``llava-onevision-0.5b``, ``llava-next-video-7b``),
    hub id or local directory, through ``from_pretrained`` with ``trust_remote_code=False`` (code shipped with a
    model is never run, and no prompt asks). ``revision`` pins a hub backbone's commit; ``tokenizer``: the
    one saved with a checkpoint, used instead of building the tiny one."""
    from transformers import (
        AutoConfig,
        AutoTokenizer,
        LlavaNextVideoForConditionalGeneration,
        LlavaOnevisionForConditionalGeneration,
    )

    if is_built(name_or_path):
        from transformers import LlavaOnevisionForConditionalGeneration as Tiny

        tokenizer = tokenizer if tokenizer is not None else tiny_tokenizer()
        with torch.random.fork_rng(devices=[]):  # the same weights every time, the caller's RNG untouched
            torch.manual_seed(0)
            model = Tiny(tiny_config(len(tokenizer), TINY_PATCH[name_or_path])).to(dtype)
        for config in (model.config, model.config.text_config, model.config.vision_config):
            config._attn_implementation = attn_implementation
        preprocessor = {"image_mean": [0.5] * 3, "image_std": [0.5] * 3, "size": {"height": TINY_IMAGE}}
        return Backbone(model, tokenizer, preprocessor, name_or_path)
    source = check_backbone(name_or_path)
    # trust_remote_code=False at every entry point: a folder or hub repository whose config or tokenizer
    # config maps to its own Python code (``auto_map``) is loaded with transformers' built-in classes or
    # refused; the code is never run, and transformers never asks (it would prompt on a terminal if unset)
    never_run_code = {"trust_remote_code": False, "local_files_only": local_only, "revision": revision}
    config = _without_custom_code(
        lambda: AutoConfig.from_pretrained(source, **never_run_code),
        f"backbone {source!r} needs its own Python code to load (auto_map in its config); marl-vlcm never runs "
        f"code from a model (trust_remote_code=False): use a backbone of a supported transformers model type "
        f"({', '.join(SUPPORTED_TYPES)})")
    classes = {"llava_onevision": LlavaOnevisionForConditionalGeneration,
               "llava_next_video": LlavaNextVideoForConditionalGeneration}
    if config.model_type not in classes:
        raise ValueError(f"backbone {source!r} has model_type {config.model_type!r}; supported: "
                         f"{', '.join(SUPPORTED_TYPES)}")
    model = classes[config.model_type].from_pretrained(source, dtype=dtype, attn_implementation=attn_implementation,
                                                       **never_run_code)
    tokenizer = _without_custom_code(
        lambda: AutoTokenizer.from_pretrained(source, **never_run_code),
        f"backbone {source!r}: its tokenizer needs its own Python code to load (auto_map in "
        "tokenizer_config.json); marl-vlcm never runs code from a model (trust_remote_code=False)")
    return Backbone(model, tokenizer, _preprocessor(source, local_only, revision), name_or_path)
