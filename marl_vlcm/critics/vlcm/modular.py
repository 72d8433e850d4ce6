"""The modular MA-VLCM backbone: a vision part, a text part and the fusion transformer, each a config choice.

- ``vision``: ``backbone`` (the backbone's own tower: ``tiny``'s SigLIP) or ``efficientnet-lite0`` (ImageNet
  weights, frozen, at ``vision_resolution``, cut after ``vision_cut``, average-pooled to ``vision_tokens`` per
  frame), followed by a trainable :class:`VisualAdapter` to the fusion width;
- ``text``: ``backbone`` (the backbone's tokenizer and embeddings) or ``minilm`` (all-MiniLM-L6-v2, frozen: its
  token states, each sentence and clause encoded once (:func:`segments`), through a trainable projection);
- ``fusion``: the backbone's causal language model reads the prompt tokens, the visual tokens and the GATv2
  ``<OBS>_t`` tokens (:mod:`marl_vlcm.critics.vlcm.model`).

``film=true`` adds FiLM conditioning (Perez et al. 2018; RT-1's EfficientNet conditioned by a frozen sentence
encoder): a learned attention pooling of the prompt's token states gives a per-channel scale and shift of the
visual tokens, applied above the frozen tower so that its cached features stay valid. It starts as the
identity (zero-initialised), so a FiLM model begins as the same model without it.

The frozen parts hang off the backbone module (``backbone.vision_part``, ``backbone.text_part``), so that they
are never trained, saved in a checkpoint or in a MAPPO state dict, like the backbone's own weights. Their
outputs are deterministic functions of a frame or a prompt, so :class:`FeatureCache` keeps them by content.
"""

from __future__ import annotations

import hashlib
import math
import re

import torch
import torch.nn.functional as F
from torch import nn

from marl_vlcm.critics.vlcm.efficientnet import load_efficientnet_lite0
from marl_vlcm.critics.vlcm.parts import load_minilm


class FrozenVision(nn.Module):
    """EfficientNet-Lite0 as a frozen feature extractor: ``(N, 3, r, r)`` uint8 frames -> ``(N, tokens,
    channels)``, the frame resized to ``resolution`` (antialiased bilinear), normalised as ImageNet was, the
    tower cut after ``cut`` and its map average-pooled to a ``sqrt(tokens)`` grid (row-major: north first)."""

    def __init__(self, resolution: int, cut: str, tokens: int) -> None:
        super().__init__()
        stages = 7 if cut == "head" else int(cut.removeprefix("stage"))
        self.tower = load_efficientnet_lite0(stages, head=cut == "head").to(memory_format=torch.channels_last)
        self.resolution, self.grid, self.cut, self.channels = resolution, math.isqrt(tokens), cut, self.tower.channels

    @torch.no_grad()
    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        x = frames.contiguous().float()
        if x.shape[-1] != self.resolution or x.shape[-2] != self.resolution:
            x = F.interpolate(x, size=(self.resolution, self.resolution), mode="bilinear", antialias=True,
                              align_corners=False)
        x = ((x / 255.0 - self.tower.mean) / self.tower.std).contiguous(memory_format=torch.channels_last)
        features = F.adaptive_avg_pool2d(self.tower.features(x), self.grid)
        return features.flatten(2).transpose(1, 2).contiguous()


SEGMENT_END = re.compile(r"(?<=[.,:;])\s+")


def segments(prompt: str) -> list[str]:
    """A prompt's segments: its pieces between sentence and clause punctuation (``.``, ``,``, ``:``, ``;``
    followed by a space). A world's prompt is a task sentence stating its constraint and a goal sentence
    that changes every episode (``Goals: the red robot to the centre, ...``); cut at its commas, the goal
    sentence is a few of a small set of clauses."""
    return [piece for piece in SEGMENT_END.split(prompt.strip()) if piece]


class FrozenText(nn.Module):
    """all-MiniLM-L6-v2, frozen: a prompt -> token states ``(P, 384)``: its :func:`segments` each encoded on
    its own (last-layer states, ``[CLS]`` and ``[SEP]`` left out) and concatenated, each segment's states
    computed once and kept. So a MAPPO rollout, whose every episode states new goals, encodes a few new
    clauses, not a new prompt per episode (about 15 ms each on one thread). An empty prompt has no tokens."""

    def __init__(self, capacity: int = 100_000) -> None:
        super().__init__()
        self.encoder, self.tokenizer = load_minilm()
        self.width = int(self.encoder.config.hidden_size)
        self.capacity = capacity
        self._states: dict[str, torch.Tensor] = {}

    @torch.no_grad()
    def forward(self, prompt: str) -> torch.Tensor:
        pieces = segments(prompt)
        new = [p for p in dict.fromkeys(pieces) if p not in self._states]
        if new:  # one padded batch of the new segments
            batch = self.tokenizer(new, truncation=True, padding=True, return_tensors="pt")
            states = self.encoder(**batch).last_hidden_state.float()
            fresh = {p: states[i, 1:int(batch["attention_mask"][i].sum()) - 1].clone() for i, p in enumerate(new)}
            if len(self._states) + len(fresh) > self.capacity:
                self._states.clear()  # a bound on memory: start afresh (the states are recomputed alike)
            self._states.update(fresh)
            lookup = {**self._states, **fresh}
        else:
            lookup = self._states
        if not pieces:
            return torch.zeros(0, self.width)
        return torch.cat([lookup[p] for p in pieces])


class Film(nn.Module):
    """FiLM parameters ``(scale, shift)`` ``[B, width]`` from a batch of prompts' token states: one learned
    query attends over each prompt's tokens (so the words that differ between prompts can carry the weight),
    then a linear layer, zero-initialised, gives ``1 + scale`` and ``shift`` (the identity at the start)."""

    def __init__(self, text_width: int, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(text_width)
        self.query = nn.Parameter(torch.zeros(text_width))
        self.out = nn.Linear(text_width, 2 * width)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, states: list[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
        pooled = []
        for s in states:
            if not len(s):  # an empty prompt (no token) pools to zero
                pooled.append(self.query.new_zeros(self.query.shape))
                continue
            keys = self.norm(s)
            weights = torch.softmax(keys @ self.query / math.sqrt(keys.shape[-1]), 0)
            pooled.append(weights @ keys)
        scale, shift = self.out(torch.stack(pooled)).chunk(2, -1)
        return 1.0 + scale, shift


class VisualAdapter(nn.Module):
    """The trainable map from a frozen tower's features ``[..., channels]`` to the fusion width: LayerNorm,
    linear, (FiLM), GELU, linear."""

    def __init__(self, channels: int, width: int) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(channels)
        self.inp = nn.Linear(channels, width)
        self.out = nn.Linear(width, width)

    def forward(self, features: torch.Tensor, film: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        x = self.inp(self.norm(features))
        if film is not None:
            x = modulate(x, *film)
        return self.out(F.gelu(x))


def modulate(tokens: torch.Tensor, scale: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """FiLM of ``tokens [B, ..., width]`` by per-clip ``scale``/``shift`` ``[B, width]``."""
    view = (tokens.shape[0],) + (1,) * (tokens.dim() - 2) + (tokens.shape[-1],)
    return tokens * scale.view(view).to(tokens.dtype) + shift.view(view).to(tokens.dtype)


class FeatureCache:
    """Frozen-tower features by frame content (a 128-bit BLAKE2 digest of the frame's bytes), so a frame seen
    again (a dataset frame at every epoch, a frame shared by overlapping clips) costs a look-up. Holds at most
    ``capacity`` frames; beyond it, new frames are computed and not kept."""

    def __init__(self, capacity: int = 400_000) -> None:
        self.capacity = capacity
        self._features: dict[bytes, torch.Tensor] = {}
        self.hits = self.misses = 0

    def __len__(self) -> int:
        return len(self._features)

    def __call__(self, frames: torch.Tensor, compute) -> torch.Tensor:
        """``compute(frames[i])`` for the frames not cached, in one call, and the rest from the cache."""
        flat = frames.contiguous().view(frames.shape[0], -1).numpy()
        keys = [hashlib.blake2b(row.tobytes(), digest_size=16).digest() for row in flat]
        missing = [i for i, key in enumerate(keys) if key not in self._features]
        self.hits += len(keys) - len(missing)
        self.misses += len(missing)
        fresh = {}
        if missing:
            computed = compute(frames[missing])
            for row, i in enumerate(missing):
                fresh[keys[i]] = computed[row]
            if len(self._features) + len(fresh) <= self.capacity:
                self._features.update(fresh)
        return torch.stack([fresh[k] if k in fresh else self._features[k] for k in keys])
