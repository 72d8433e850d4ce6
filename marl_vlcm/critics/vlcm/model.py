"""The MA-VLCM: a graph module over the agents, ``<OBS>_t`` tokens spliced between the frames' visual
tokens, a causal VLM, and value/interval heads on the hidden state at each ``<OBS>_t``.

Input sequence of a clip of ``L`` steps: ``[prompt] ([frame_t tokens][<OBS>_t]) x L``. The language model
is causal, so the hidden state at ``<OBS>_t`` has seen frames and observations up to ``t`` only: one
forward values every step of the clip (:meth:`VisionLanguageCritic.forward` returns all of them).
Steps outside the episode (``valid`` False) are masked out of attention (those after a clip's last valid step
need no mask: nothing valid attends to them).
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from tensordict import TensorDict
from torch import nn

from marl_vlcm.critics import checkpoint as files
from marl_vlcm.critics.checkpoint import (
    FILE_ENTRIES,
    FORMAT,
    FORMAT_VERSION,
    TOKENIZER,
    backbone_fingerprint,
    card_adapters,
    check_fingerprint,
    read_card,
    write_atomically,
    write_card,
    write_tensors,
)
from marl_vlcm.critics.pretrained import PretrainedCritic
from marl_vlcm.critics.vlcm.backbones import BACKBONES, SPECIAL_TOKENS, is_built, load_backbone
from marl_vlcm.critics.vlcm.config import VlcmModelConfig, model_config, world_family  # noqa: F401  (re-exported)
from marl_vlcm.critics.vlcm.modular import FeatureCache, Film, FrozenText, FrozenVision, VisualAdapter, modulate
from marl_vlcm.critics.vlcm.parts import PARTS
from marl_vlcm.envs.info import ObservationLayout
from marl_vlcm.envs.registry import observation_layout

# LoRA targets, as full-match regexes on module paths: the vision tower's and the LM's attention and MLP
# projections only, so the VLCM's own modules (graph, projection, heads) never match.
LORA_TARGETS = (r".*vision_tower.*\.(self_attn\.(q_proj|k_proj|v_proj|out_proj)|mlp\.(fc1|fc2))"
                r"|.*language_model.*\.(self_attn\.(q_proj|k_proj|v_proj|o_proj)|mlp\.(gate_proj|up_proj|down_proj))")
QUANTILES = (0.05, 0.95)
# steps left before the time limit are scaled by this and capped at 1: at gamma = 0.99, rewards more than
# 500 steps ahead weigh under 0.7%
TIME_LEFT_SCALE = 500.0


def graph_features(obs: torch.Tensor, layout: ObservationLayout | None, n_agents: int
                   ) -> tuple[torch.Tensor, torch.Tensor]:
    """The graph's inputs from one world's observations ``[..., n, p]``: node features ``[..., n, q]``
    that carry only each agent's own quantities (the observation without its ``layout.per_other`` slots
    of the other agents), and the relative features ``[..., n, n, layout.edge_width]`` of every ordered
    pair, ``[..., i, j, :]`` being agent ``j`` seen from agent ``i`` (see :func:`relative_features`).
    So the input columns are the same for any team size: other agents reach a node only through the
    graph's messages. ``layout=None`` (undeclared): the observation as it is, no relative features."""
    if layout is None:
        return obs, obs.new_zeros(*obs.shape[:-1], obs.shape[-2], 0)
    others = layout.others(n_agents)
    nodes = torch.cat([obs[..., :layout.own], obs[..., layout.own + others:]], -1)
    return nodes, relative_features(obs[..., :layout.own], layout)


def relative_features(own: torch.Tensor, layout: ObservationLayout) -> torch.Tensor:
    """``[..., n, n, layout.edge_width]`` from the agents' own features ``[..., n, own]``: for the pair
    ``(i, j)``, the offset ``p_j - p_i`` (in ``i``'s frame when the layout declares a heading) and its
    length, then ``(cos, sin)`` of ``j``'s heading relative to ``i``'s, then ``j``'s velocity minus
    ``i``'s in ``i``'s frame (each only when the layout declares the columns it needs)."""
    if layout.position is None:
        return own.new_zeros(*own.shape[:-1], own.shape[-2], 0)
    position = own[..., list(layout.position)]
    offset = position[..., None, :, :] - position[..., :, None, :]  # [..., i, j, 2] = p_j - p_i
    parts = [offset]
    if layout.heading is not None:
        cos, sin = own[..., layout.heading[0]], own[..., layout.heading[1]]
        cos_i, sin_i, cos_j, sin_j = cos[..., :, None], sin[..., :, None], cos[..., None, :], sin[..., None, :]

        def in_frame_of_i(vector: torch.Tensor) -> torch.Tensor:
            x, y = vector[..., 0], vector[..., 1]
            return torch.stack([cos_i * x + sin_i * y, cos_i * y - sin_i * x], -1)

        parts = [in_frame_of_i(offset)]
        parts.append(torch.stack([cos_j * cos_i + sin_j * sin_i, sin_j * cos_i - cos_j * sin_i], -1))
        if layout.speed is not None:
            velocity = own[..., layout.speed, None] * torch.stack([cos, sin], -1)  # [..., n, 2]
            parts.append(in_frame_of_i(velocity[..., None, :, :] - velocity[..., :, None, :]))
    distance = torch.linalg.vector_norm(offset, dim=-1, keepdim=True)
    return torch.cat([parts[0], distance, *parts[1:]], -1)


@functools.lru_cache(maxsize=None)
def world_layout(world: str) -> ObservationLayout | None:
    """The observation layout world ``world`` declares with its default config, from the env registry (no
    world is built): the fallback for clips that carry no ``layout`` of their own."""
    return observation_layout(world)


@dataclass
class GraphInputs:
    """What the graph module reads: ``nodes [B, L, n, node_width]`` (own observation part, action, time
    left; zero-padded), ``edges [B, L, n, n, edge_width]`` (relative features, ``[.., i, j, :]``: ``j``
    seen from ``i``), ``edge_mask [B, L, n, n]`` (the communication graph plus self loops, between valid
    agents: ``j`` sends to ``i``), ``agent_mask [B, L, n]``, each clip's world family and the number of
    observation columns of its nodes (before padding)."""

    nodes: torch.Tensor
    edges: torch.Tensor
    edge_mask: torch.Tensor
    agent_mask: torch.Tensor
    families: list[str]
    node_columns: list[int]


class GraphEncoder(nn.Module):
    """``h_t``: GATv2 over each step's communication graph (plus self loops) on node features
    ``[own part of o_t^i, a_t^i]`` (and the steps left, with ``cfg.time_left``) with the pairs' relative
    features as edge features, mean-pooled over the valid agents (:class:`GraphInputs`, built by
    :meth:`inputs`). Masked agents are dropped from the graph, so they influence nothing; per-node inputs,
    per-edge relative features, GAT and mean pooling make ``h_t`` permutation invariant and its inputs
    independent of the team size."""

    def __init__(self, cfg: VlcmModelConfig) -> None:
        super().__init__()
        from torch_geometric.nn import GATv2Conv

        width = cfg.obs_width + cfg.action_width + int(cfg.time_left)
        self.time_left = cfg.time_left
        self.obs_width, self.action_width, self.edge_width = cfg.obs_width, cfg.action_width, cfg.edge_width
        self.encoders = nn.ModuleDict({f: nn.Sequential(nn.Linear(width, cfg.gat_hidden), nn.GELU())
                                       for f in cfg.families})
        self.edge_encoders = nn.ModuleDict({f: nn.Sequential(nn.Linear(cfg.edge_width, cfg.gat_hidden), nn.GELU())
                                            for f in cfg.families})
        self.convs = nn.ModuleList(GATv2Conv(cfg.gat_hidden, cfg.gat_hidden // cfg.gat_heads, heads=cfg.gat_heads,
                                             add_self_loops=False, edge_dim=cfg.gat_hidden)
                                   for _ in range(cfg.gat_layers))
        self.norms = nn.ModuleList(nn.LayerNorm(cfg.gat_hidden) for _ in range(cfg.gat_layers))
        self.families, self.input_norm = list(cfg.families), cfg.input_norm
        if cfg.input_norm:  # per-family standardisation of the node and edge features (set_input_statistics)
            self.register_buffer("input_shift", torch.zeros(len(cfg.families), width))
            self.register_buffer("input_scale", torch.ones(len(cfg.families), width))
            self.register_buffer("edge_shift", torch.zeros(len(cfg.families), cfg.edge_width))
            self.register_buffer("edge_scale", torch.ones(len(cfg.families), cfg.edge_width))
            # observation columns of the nodes each family was trained on (0: not recorded, or mixed), so that
            # a model is not fed another layout of its family (an Offroad world with another planner_hint)
            self.register_buffer("node_columns", torch.zeros(len(cfg.families), dtype=torch.long))

    def inputs(self, obs: torch.Tensor, actions: torch.Tensor, adjacency: torch.Tensor, agent_mask: torch.Tensor,
               families: list[str], layouts: list[ObservationLayout | None],
               time_left: torch.Tensor | None = None, team_sizes: list[int] | None = None,
               obs_widths: list[int] | None = None) -> GraphInputs:
        """The :class:`GraphInputs` of ``obs [B, L, n, p]``, ``actions [B, L, n, a]``, ``adjacency [B, L, n, n]``,
        ``agent_mask [B, L, n]``, each clip's family and observation layout, ``time_left [B, L]``, each
        clip's team size (``None``: its agents valid at some step) and observation width (``None``: ``p``)."""
        n = obs.shape[-2]
        if team_sizes is None:
            team_sizes = agent_mask.any(1).sum(-1).tolist()
        widths = obs_widths or [obs.shape[-1]] * obs.shape[0]
        nodes, edges = [], []
        for o, layout, team, width in zip(obs, layouts, team_sizes, widths):
            node, edge = graph_features(o[..., :int(width)], layout, max(int(team), 1))
            nodes.append(node)
            edges.append(edge)
        columns = [node.shape[-1] for node in nodes]
        if self.input_norm:
            trained = self.node_columns.tolist()
            for family, width in zip(families, columns):
                expected = trained[self.families.index(family)] if family in self.families else 0
                if expected and width != expected:
                    raise ValueError(f"a {family} clip gives {width} node observation columns; this model was "
                                     f"trained on {expected} (another layout of the world: an Offroad world with "
                                     "another planner_hint?)")
        node_width, edge_width = max(x.shape[-1] for x in nodes), max(e.shape[-1] for e in edges)
        if node_width > self.obs_width or actions.shape[-1] > self.action_width or edge_width > self.edge_width:
            raise ValueError(f"node observations of width {node_width} / actions of width {actions.shape[-1]} / "
                             f"edge features of width {edge_width} exceed the model's obs_width={self.obs_width} / "
                             f"action_width={self.action_width} / edge_width={self.edge_width}")
        x = torch.cat([torch.stack([F.pad(node, (0, self.obs_width - node.shape[-1])) for node in nodes]),
                       F.pad(actions, (0, self.action_width - actions.shape[-1]))], -1)
        if self.time_left:
            if time_left is None:
                raise ValueError("this model reads each step's time_left (model.time_left=true); the clips have none")
            left = (time_left.to(x.dtype) / TIME_LEFT_SCALE).clamp(max=1.0)
            x = torch.cat([x, left[..., None, None].expand(*x.shape[:-1], 1)], -1)
        e = torch.stack([F.pad(edge, (0, self.edge_width - edge.shape[-1])) for edge in edges])
        loops = torch.eye(n, dtype=torch.bool, device=obs.device)
        edge_mask = ((adjacency > 0) | loops) & agent_mask[..., :, None] & agent_mask[..., None, :]
        return GraphInputs(x, e, edge_mask, agent_mask, list(families), columns)

    @torch.no_grad()
    def set_input_statistics(self, family: str, nodes: torch.Tensor, edges: torch.Tensor, columns: int = 0) -> None:
        """Standardise ``family``'s node features with the mean and std of ``nodes`` ``[N, width]`` and its
        edge features with those of ``edges`` ``[E, edge_width]`` (stds floored at 0.1, so a rare binary
        feature is not blown up; standardised features are clipped to +-5 in ``forward``), and record the
        number of node observation ``columns`` they came from (0: several), which later inputs must have."""
        index = self.families.index(family)
        self.node_columns[index] = columns
        self.input_shift[index] = nodes.mean(0)
        self.input_scale[index] = nodes.std(0).clamp(min=0.1)
        self.edge_shift[index] = edges.mean(0)
        self.edge_scale[index] = edges.std(0).clamp(min=0.1)

    def _encode(self, features: torch.Tensor, families: list[str], encoders: nn.ModuleDict,
                shift: str, scale: str) -> torch.Tensor:
        """Per-family encoding of ``[B, ...]`` features (standardised first with ``input_norm``)."""
        unknown = sorted({f for f in families if f not in encoders})
        if unknown:
            raise ValueError(f"no input encoder for world family {unknown}; valid: {', '.join(encoders)}")
        out = features.new_zeros(*features.shape[:-1], self.convs[0].in_channels)
        for family in sorted(set(families)):
            rows = torch.tensor([f == family for f in families], device=features.device)
            chosen = features[rows]
            if self.input_norm:
                index = self.families.index(family)
                chosen = ((chosen - getattr(self, shift)[index]) / getattr(self, scale)[index]).clamp(-5.0, 5.0)
            out[rows] = encoders[family](chosen).to(out.dtype)  # bf16 under autocast
        return out

    def node_states(self, inputs: GraphInputs) -> torch.Tensor:
        """``[B, L, n, gat_hidden]``: each agent's state after the GAT layers (zero for masked agents)."""
        b, steps, n = inputs.nodes.shape[:3]
        hidden = self._encode(inputs.nodes, inputs.families, self.encoders, "input_shift", "input_scale")
        mask = inputs.agent_mask.reshape(-1)  # [B*L*n]
        index = torch.cumsum(mask.long(), 0) - 1  # compact node index of each valid node
        nodes = hidden.reshape(-1, hidden.shape[-1])[mask]
        graph, dst, src = inputs.edge_mask.reshape(b * steps, n, n).nonzero(as_tuple=True)
        edge_index = torch.stack([index[graph * n + src], index[graph * n + dst]])  # j = src sends to i = dst
        edge_attr = self._encode(inputs.edges, inputs.families, self.edge_encoders, "edge_shift", "edge_scale")
        edge_attr = edge_attr.reshape(b * steps, n, n, -1)[graph, dst, src]
        for conv, norm in zip(self.convs, self.norms):
            nodes = norm(nodes + F.gelu(conv(nodes, edge_index, edge_attr)))
        states = hidden.new_zeros(b * steps * n, nodes.shape[-1])
        states[mask] = nodes.to(states.dtype)
        return states.view(b, steps, n, -1)

    def forward(self, inputs: GraphInputs) -> torch.Tensor:
        """``h [B, L, gat_hidden]``: the node states mean-pooled over the valid agents (zero where a step has
        no valid agent)."""
        weights = inputs.agent_mask.float().unsqueeze(-1)
        return (self.node_states(inputs) * weights).sum(2) / weights.sum(2).clamp(min=1.0)


class VisionLanguageCritic(PretrainedCritic, library_name="marl-vlcm",
                           tags=["ma-vlcm", "multi-agent-reinforcement-learning", "value-function"]):
    """The MA-VLCM, the ``vlcm`` critic's pretrained model. Trainable: graph module, ``W_proj``, ``<OBS>`` and
    time embeddings, heads (and the LoRA adapters with ``adapters=lora``); the backbone's own weights are always
    frozen.

    Shared as the Hugging Face Hub shares models (:class:`~marl_vlcm.critics.pretrained.PretrainedCritic`):
    ``VisionLanguageCritic.from_pretrained(folder_or_hub_id, revision=...)``, ``save_pretrained(folder)`` and
    ``push_to_hub(repo_id)``; the layout is described in :mod:`marl_vlcm.critics.checkpoint`.
    ``card`` holds the training metadata saved with it (clip convention, horizon, gamma, data, recipe).
    """

    critic_name = "vlcm"
    config_class = VlcmModelConfig
    interval = True
    reads_frames = True

    def __init__(self, cfg: VlcmModelConfig, backbone=None, tokenizer=None, attn_implementation: str = "sdpa") -> None:
        super().__init__(cfg)
        dtype = torch.bfloat16 if cfg.dtype == "bf16" else torch.float32
        self.backbone = backbone if backbone is not None else load_backbone(
            cfg.backbone, dtype=dtype, revision=cfg.backbone_revision, tokenizer=tokenizer,
            attn_implementation=attn_implementation)
        attach_parts(self.backbone, cfg)
        self.backbone.requires_grad_(False)
        if cfg.gradient_checkpointing:
            self.backbone.model.gradient_checkpointing_enable()
        if cfg.adapters == "lora":
            self._add_lora()
        width = self.backbone.hidden_size
        self.graph = GraphEncoder(cfg) if cfg.graph else None  # None: the no-GAT ablation
        self.obs_proj = nn.Linear(cfg.gat_hidden, width) if cfg.graph else None
        self.obs_token = nn.Parameter(torch.zeros(width))
        self.time_embedding = nn.Embedding(cfg.max_steps, width)
        nn.init.normal_(self.time_embedding.weight, std=0.02)
        features = width + (cfg.gat_hidden if cfg.graph else 0)  # LM hidden at <OBS>_t and the skip from h_t
        self.value_head = nn.Linear(features, 1)
        self.interval_head = nn.Linear(features, len(QUANTILES))
        # returns are predicted as shift + scale * head with the training data's statistics per world
        # family (their reward scales differ by 30x), and intervals are widened by a split-conformal margin
        # per family, set at calibration
        families = len(cfg.families)
        self.register_buffer("value_shift", torch.zeros(families))
        self.register_buffer("value_scale", torch.ones(families))
        self.register_buffer("conformal_margin", torch.zeros(families))
        self._prompt_cache: dict[str, torch.Tensor] = {}
        # the modular parts' trainable modules (none with the backbone's own parts: the same model, and the same
        # random initialisation, as before they existed)
        text_width = self.backbone.text_part.width if cfg.text == "minilm" else width
        self.text_proj = nn.Linear(text_width, width) if cfg.text == "minilm" else None
        vision = getattr(self.backbone, "vision_part", None) if cfg.vision != "backbone" else None
        self.visual_adapter = VisualAdapter(vision.channels, width) if vision is not None else None
        self.film = Film(text_width, width) if cfg.film else None
        self.film_obs = Film(text_width, cfg.gat_hidden) if cfg.film_obs else None
        self.feature_cache = FeatureCache() if vision is not None else None

    def write_pretrained(self, directory: Path, card: dict[str, Any]) -> None:
        self.write_checkpoint(directory, card)

    def write_checkpoint(self, directory: str | Path, card: dict[str, Any]) -> Path:
        """Write every file of a checkpoint of this model, with the training metadata ``card`` (convention,
        horizon, gamma, step, ...), into ``directory`` (not atomic: see :meth:`save_pretrained`)."""
        directory = Path(directory)
        cfg = asdict(self.cfg)
        cfg.pop("mode", None)  # the deprecated word (``adapters`` says it)
        cfg["backbone_revision"] = (cfg.get("backbone_revision")
                                    or getattr(self.backbone.model.config, "_commit_hash", None))
        state = self.trainable_state_dict()
        lora_config = None
        if any("lora_" in k for k in state):
            from peft import LoraConfig

            source = BACKBONES[cfg["backbone"]].source if cfg["backbone"] in BACKBONES else cfg["backbone"]
            lora_config = LoraConfig(r=cfg["lora_rank"], lora_alpha=cfg["lora_alpha"], lora_dropout=cfg["lora_dropout"],
                                     target_modules=self.lora_targets(), bias="none", base_model_name_or_path=source,
                                     revision=cfg["backbone_revision"])
        write_tensors(directory, state, lora_config)
        if is_built(self.backbone.name):  # built, not downloaded: the tokenizer travels with the checkpoint
            (directory / TOKENIZER).write_text(self.backbone.tokenizer.backend_tokenizer.to_str())
        parts = {role: PARTS[name].card() for role, name in (("vision", cfg["vision"]), ("text", cfg["text"]))
                 if name in PARTS}
        write_card(directory, {**card, "critic": self.critic_name, "format": FORMAT, "format_version": FORMAT_VERSION,
                               "model": cfg, "backbone_fingerprint": backbone_fingerprint(self.backbone),
                               **({"pretrained_parts": parts} if parts else {})})
        return directory

    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: str | None = None,
                         force_download: bool = False, local_files_only: bool = False, token: str | bool | None = None,
                         backbone=None, overrides: dict[str, Any] | None = None,
                         **model_overrides: Any) -> "VisionLanguageCritic":
        directory = files.resolve(model_id, revision, cache_dir=cache_dir, force_download=force_download,
                                  local_files_only=local_files_only, token=token)
        return cls.load_pretrained(directory, {**(overrides or {}), **model_overrides}, backbone=backbone)

    @classmethod
    def load_pretrained(cls, directory: str | Path, overrides: dict[str, Any] | None = None,
                        backbone=None) -> "VisionLanguageCritic":
        """:func:`load_critic`'s model (``overrides``: of its :class:`VlcmModelConfig`)."""
        return load_critic(directory, backbone=backbone, **(overrides or {}))[0]

    @classmethod
    def check_pretrained(cls, directory: str | Path) -> dict[str, Any]:
        """The card of a checkpoint ``evaluate-critic`` can value clips with: it records how its clips are cut
        (not a bare ``save_pretrained`` folder) and its weights are finite."""
        card = files.check_card(directory, read_card(directory))
        files.check_finite_weights(directory)
        return card

    # -- the pretrained-critic contract ------------------------------------------------------------------
    def pretrained_state(self) -> dict[str, torch.Tensor]:
        return self.trainable_state_dict()

    def value_clips(self, clips: TensorDict) -> TensorDict:
        """Each clip's value and calibrated interval at its ``value_index`` (its value under either
        convention)."""
        return clip_values(self(clips), clips["value_index"])

    def clip_settings(self) -> dict[str, Any]:
        """The clips of its card: convention, horizon, gamma, actions and the constant prompt, if any."""
        card = self.card
        return {"horizon": card["horizon"], "convention": card["convention"], "gamma": card["gamma"],
                "actions": card.get("actions", "current"), "constant_prompt": card.get("constant_prompt")}

    def describe(self) -> dict[str, Any]:
        cfg = self.cfg
        return {"kind": f"MA-VLCM {cfg.backbone}", "backbone": cfg.backbone, "adapters": cfg.adapters,
                "vision": cfg.vision, "text": cfg.text, "film": cfg.film,
                "film_obs": cfg.film_obs}

    def record_evaluation(self, directory: str | Path, table: str) -> None:
        """The evaluation table goes into the checkpoint's model card (``README.md``)."""
        files.write_model_card(directory, read_card(directory), evaluation=table)

    def _add_lora(self) -> None:
        from peft import LoraConfig, inject_adapter_in_model

        cfg = self.cfg
        config = LoraConfig(r=cfg.lora_rank, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                            target_modules=self.lora_targets(), bias="none")
        inject_adapter_in_model(config, self.backbone.model)
        for name, param in self.backbone.model.named_parameters():
            param.requires_grad_("lora_" in name)

    def lora_targets(self) -> str:
        """The modules LoRA adapts (a full-match regex): :data:`LORA_TARGETS`, or the top ``lora_layers``
        LM layers' projections only."""
        if self.cfg.lora_layers is None:
            return LORA_TARGETS
        return top_layer_targets(self.lm_layers, self.cfg.lora_layers)

    @property
    def lm_layers(self) -> int:
        """Depth of the backbone's language model."""
        return len(self.backbone.language_model.layers)

    def trainable_state_dict(self) -> dict[str, torch.Tensor]:
        """What a checkpoint holds: every trainable tensor (heads, graph, adapters) and the buffers."""
        names = {n for n, p in self.named_parameters() if p.requires_grad}
        state = self.state_dict()
        return {k: v for k, v in state.items() if k in names or not k.startswith("backbone.")}

    def prompt_ids(self, prompt: str) -> torch.Tensor:
        """``(P,)`` token ids of a prompt (cached per prompt)."""
        if prompt not in self._prompt_cache:
            self._prompt_cache[prompt] = self.backbone.tokenizer(prompt, return_tensors="pt").input_ids[0]
        return self._prompt_cache[prompt]

    def prompt_length(self, prompt: str) -> int:
        """Tokens of a prompt in the fusion LM's sequence (the text part's tokenizer)."""
        return len(self.backbone.text_part(prompt)) if self.text_proj is not None else len(self.prompt_ids(prompt))

    def prompt_states(self, prompt: str) -> torch.Tensor:
        """``(P, text width)`` the text part's token states of a prompt: the backbone's embeddings, or the frozen
        MiniLM's last-layer states (``text=minilm``, encoded segment by segment, each kept)."""
        if self.text_proj is not None:
            return self.backbone.text_part(prompt).to(self.obs_token.device)
        return self.backbone.embed(self.prompt_ids(prompt).to(self.obs_token.device))

    def prompt_embeddings(self, prompt: str) -> torch.Tensor:
        """``(P, width)`` embeddings of a prompt, as the fusion LM reads them."""
        states = self.prompt_states(prompt)
        return states if self.text_proj is None else self.text_proj(states)

    def visual_features(self, frames: torch.Tensor, cache: bool = True) -> torch.Tensor:
        """``(N, 3, r, r)`` uint8 frames -> ``(N, k, channels)``: the vision part's output, a function of each
        frame alone (so callers may compute it once per frame): the backbone's visual tokens, or the frozen
        EfficientNet's pooled features (``vision=efficientnet-lite0``, kept by frame content in
        :attr:`feature_cache` unless ``cache=False``). :meth:`sequence` maps them to the fusion width."""
        if self.feature_cache is None:
            return self.backbone.frame_tokens(frames)
        if not cache:
            return self.backbone.vision_part(frames)
        return self.feature_cache(frames.cpu(), self.backbone.vision_part).to(self.obs_token.device)

    def visual_tokens(self, features: torch.Tensor, prompts: list[str]) -> torch.Tensor:
        """``[B, L, k, width]`` visual tokens the fusion LM reads from :meth:`visual_features` ``[B, L, k, c]``
        of clips with ``prompts``: through the trainable adapter (a frozen tower's features), FiLM-modulated by
        each clip's prompt (``film=true``)."""
        film = self.film([self.prompt_states(p) for p in prompts]) if self.film is not None else None
        if self.visual_adapter is not None:
            return self.visual_adapter(features.float(), film)
        return features if film is None else modulate(features, *film)

    def obs_embeddings(self, clip: TensorDict) -> tuple[torch.Tensor, torch.Tensor]:
        """``(h [B, L, gat_hidden], e_obs [B, L, width])`` of a clip batch (``h [B, L, 0]`` without the graph)."""
        valid = clip["valid"]
        steps = torch.arange(valid.shape[1], device=valid.device)
        if self.graph is None:
            e = (self.obs_token + self.time_embedding(steps)).expand(valid.shape[0], -1, -1)
            return e.new_zeros(*valid.shape, 0), e
        h = self.graph(self.graph_inputs(clip))
        if self.film_obs is not None:
            h = modulate(h, *self.film_obs([self.prompt_states(p) for p in clip.get_non_tensor("prompt")]))
        e = self.obs_proj(h) + self.obs_token + self.time_embedding(steps)
        return h, e

    def graph_inputs(self, clip: TensorDict) -> GraphInputs:
        """The graph module's :class:`GraphInputs` of a clip batch: each clip's observations read with its
        ``layout`` (the world's :class:`ObservationLayout`, which the clips carry; else the one its world
        name declares by default), its world family, and the real agents at valid steps."""
        if self.graph is None:
            raise ValueError("this model has no graph module (model.graph=false)")
        worlds = clip.get_non_tensor("world")
        families = [world_family(w) for w in worlds]
        layouts = clip.get_non_tensor("layout") if "layout" in clip.keys() else [world_layout(w) for w in worlds]
        obs, valid = clip["obs"], clip["valid"]
        agent_mask = clip["agent_mask"][:, None, :].expand(-1, valid.shape[1], obs.shape[-2]) & valid[..., None]
        return self.graph.inputs(obs, clip["actions"], clip["adjacency"], agent_mask, families, list(layouts),
                                 clip.get("time_left", None), clip["agent_mask"].sum(-1).tolist(),
                                 clip["obs_mask"].any(-2).sum(-1).tolist())

    def sequence(self, clip: TensorDict, frame_tokens: torch.Tensor
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
        """Input embeddings ``[B, S, width]``, attention mask ``[B, S]``, positions of ``<OBS>_t``
        ``[B, L]`` and ``h [B, L, gat_hidden]``. ``frame_tokens``: ``[B, L, k, c]``, the frames'
        :meth:`visual_features`."""
        frame_tokens = self.visual_tokens(frame_tokens, list(clip.get_non_tensor("prompt")))
        b, steps, k, width = frame_tokens.shape
        if steps > self.cfg.max_steps:
            raise ValueError(f"a clip of {steps} steps is longer than max_steps={self.cfg.max_steps}")
        h, e_obs = self.obs_embeddings(clip)
        dtype = self.backbone.dtype  # the LM's (bf16 on GPU); graph and heads stay fp32
        body = torch.cat([frame_tokens.to(dtype), e_obs.to(dtype)[:, :, None]], 2).flatten(1, 2)  # [B, L*(k+1), w]
        # steps outside the episode are masked out, except those after a clip's last valid step: in a
        # causal LM no valid step attends to them, and a batch without padding takes SDPA's causal kernel
        valid = clip["valid"]
        trailing = valid.flip(1).cumsum(1).flip(1) == 0
        body_mask = (valid | trailing)[:, :, None].expand(-1, -1, k + 1).flatten(1)
        prompts = [self.prompt_embeddings(p) for p in clip.get_non_tensor("prompt")]
        longest = max(p.shape[0] for p in prompts)
        total = longest + body.shape[1]
        if total > self.backbone.max_positions:
            raise ValueError(f"a clip of {steps} steps needs {total} tokens, more than the backbone's context "
                             f"of {self.backbone.max_positions}")
        # prompts are left-padded (masked out, positions counted from each clip's first real token), so a
        # clip's values do not depend on the other clips of its batch
        embeds = body.new_zeros(b, total, width)
        mask = torch.zeros(b, total, dtype=torch.long, device=body.device)
        for i, p in enumerate(prompts):
            embeds[i, longest - p.shape[0]:longest] = p.to(body.dtype)
            mask[i, longest - p.shape[0]:longest] = 1
        embeds[:, longest:] = body
        mask[:, longest:] = body_mask.long()
        positions = longest + torch.arange(steps, device=body.device) * (k + 1) + k
        return embeds, mask, positions.expand(b, -1), h

    def frame_tokens(self, frames: torch.Tensor) -> torch.Tensor:
        """``[B, L, 3, r, r]`` uint8 -> ``[B, L, k, c]`` :meth:`visual_features` (each frame independently, so
        a caller may compute them once per frame and reuse them across overlapping clips)."""
        b, steps = frames.shape[:2]
        tokens = self.visual_features(frames.flatten(0, 1))
        return tokens.view(b, steps, *tokens.shape[1:])

    def forward(self, clip: TensorDict, frame_tokens: torch.Tensor | None = None) -> TensorDict:
        """Per-step outputs of a clip batch: ``value [B, L]``, ``quantiles [B, L, 2]`` (calibrated
        interval ``lower``/``upper``), ``embedding [B, L, width]`` (``Phi``) and ``h``."""
        return self.forward_keeping(clip, frame_tokens)[0]

    def forward_keeping(self, clip: TensorDict, frame_tokens: torch.Tensor | None = None,
                        keep_layer: int | None = None
                        ) -> tuple[TensorDict, torch.Tensor | None]:
        """:meth:`forward`, and with ``keep_layer`` the LM's hidden states ``[B, S, width]`` entering layer
        ``keep_layer`` (``0``: the input embeddings), from which :meth:`forward_from_layer` recomputes the
        layers above (the ``<OBS>_t`` tokens are at ``position_of_obs``)."""
        if frame_tokens is None:
            frame_tokens = self.frame_tokens(clip["frames"])
        embeds, mask, positions, h = self.sequence(clip, frame_tokens)
        position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
        phi = self.backbone.hidden_states_at(embeds, mask, position_ids, positions, keep_layer=keep_layer)
        phi, kept = phi if keep_layer is not None else (phi, None)
        return self.outputs(phi.float(), h, clip.get_non_tensor("world")), kept

    def forward_from_layer(self, hidden: torch.Tensor, h: torch.Tensor, worlds: list[str], prompt_length: int,
                           start: int, padding: torch.Tensor | None = None) -> TensorDict:
        """:meth:`forward`'s outputs from the hidden states ``[B, S, width]`` entering LM layer ``start``
        (:meth:`forward_keeping`) of a batch whose prompts take ``prompt_length`` tokens, ``padding [B]`` of
        them left padding (``None``: none), and the graph's ``h [B, L, gat_hidden]``: layers ``start..`` and
        the heads only."""
        steps = h.shape[1]
        positions = self.position_of_obs(prompt_length, steps, hidden.shape[1], hidden.device)
        positions = positions.expand(hidden.shape[0], -1)
        phi = self.backbone.hidden_states_from(hidden, positions, start, padding)
        return self.outputs(phi.float(), h, worlds)

    def position_of_obs(self, prompt_length: int, steps: int, length: int, device=None) -> torch.Tensor:
        """``[1, steps]`` positions of the ``<OBS>_t`` tokens in a sequence of ``length`` tokens whose prompt
        has ``prompt_length`` tokens (``[prompt] ([frame_t tokens][<OBS>_t]) x L``)."""
        per_step = (length - prompt_length) // steps
        return (prompt_length + torch.arange(steps, device=device) * per_step + per_step - 1)[None]

    def outputs(self, phi: torch.Tensor, h: torch.Tensor, worlds) -> TensorDict:
        """The heads' outputs (:meth:`forward`) from ``Phi [B, L, width]`` and ``h [B, L, gat_hidden]``."""
        features = torch.cat([phi, h.float()], -1)
        raw = self.value_head(features).squeeze(-1)
        quantiles = self.interval_head(features)
        family = self.family_index(worlds)[:, None]
        shift, scale, margin = self.value_shift[family], self.value_scale[family], self.conformal_margin[family]
        value = shift + scale * raw
        q = shift[..., None] + scale[..., None] * torch.sort(quantiles, -1).values
        return TensorDict({"value": value, "raw_value": raw, "quantiles": q, "lower": q[..., 0] - margin,
                           "upper": q[..., 1] + margin, "embedding": phi, "h": h, "family": family.expand_as(raw)},
                          batch_size=value.shape)

    def value_from_features(self, features: torch.Tensor, family: torch.Tensor) -> torch.Tensor:
        """``value [...]`` from the heads' features ``[..., width + gat_hidden]`` (``[Phi, h]``) of states of
        world family ``family`` (an index, broadcast against them): :meth:`outputs`'s value alone."""
        raw = self.value_head(features).squeeze(-1)
        return self.value_shift[family] + self.value_scale[family] * raw

    def family_index(self, worlds) -> torch.Tensor:
        """``[B]`` index into ``cfg.families`` of each clip's world."""
        families = self.cfg.families
        index = []
        for world in worlds:
            family = world_family(world)
            if family not in families:
                raise ValueError(f"world {world!r} is of family {family!r}; valid: {', '.join(families)}")
            index.append(families.index(family))
        return torch.tensor(index, device=self.value_shift.device)


def attach_parts(backbone, cfg: VlcmModelConfig) -> None:
    """Hang the frozen pretrained parts ``cfg`` asks for off ``backbone`` (``vision_part``, ``text_part``), unless
    a reused backbone has them already: like the backbone's own weights, they are never trained nor saved."""
    if cfg.vision == "efficientnet-lite0":
        part = getattr(backbone, "vision_part", None)
        wanted = (cfg.vision_resolution, math.isqrt(cfg.vision_tokens), cfg.vision_cut)
        if part is None or (part.resolution, part.grid, part.cut) != wanted:
            backbone.vision_part = FrozenVision(cfg.vision_resolution, cfg.vision_cut, cfg.vision_tokens)
    if cfg.text == "minilm" and getattr(backbone, "text_part", None) is None:
        backbone.text_part = FrozenText()


def save_critic(directory: str | Path, model: VisionLanguageCritic, card: dict[str, Any]) -> Path:
    """Write a checkpoint of ``model`` with ``card`` (convention, horizon, gamma, step, ...) into ``directory``
    atomically (a sibling temp dir renamed into place); a full disk raises an ``OSError(ENOSPC)`` naming
    the directory (``model.save_pretrained(directory, card=card)``)."""
    return write_atomically(directory, lambda tmp: model.write_checkpoint(tmp, card))


def checkpoint_tokenizer(directory: str | Path, card: dict[str, Any] | None = None):
    """The tokenizer saved with a checkpoint of a built-in tiny backbone (``None`` for a downloaded one), with
    the tiny backbones' special tokens (:func:`marl_vlcm.critics.checkpoint.checkpoint_tokenizer`)."""
    return files.checkpoint_tokenizer(directory, card, pad_token=SPECIAL_TOKENS[0], unk_token=SPECIAL_TOKENS[1])


def load_critic(directory: str | Path, backbone=None,
                **model_overrides: Any) -> tuple[VisionLanguageCritic, dict[str, Any]]:
    """The :class:`VisionLanguageCritic` of a checkpoint folder and its card. ``backbone``: an already loaded
    one to reuse (not yet wrapped with adapters); it must match the checkpoint's fingerprint."""
    card = read_card(directory)
    model = VisionLanguageCritic(model_config(card, **model_overrides), backbone=backbone,
                                 tokenizer=checkpoint_tokenizer(directory, card))
    load_weights(model, directory)
    model.card = {k: v for k, v in card.items() if k not in FILE_ENTRIES}
    return model, card


def load_weights(model: VisionLanguageCritic, directory: str | Path,
                 allow_new_adapters: bool = False) -> dict[str, Any]:
    """Load a checkpoint's tensors into ``model`` in place, after checking the backbone fingerprint.
    ``allow_new_adapters``: a checkpoint without adapters may seed a model with them (its fresh adapters start
    as the identity: LoRA's B matrices are zero)."""
    card = read_card(directory)
    check_fingerprint(directory, card, model.backbone)
    state = files.read_weights(directory)
    missing = set(model.trainable_state_dict()) - set(state)
    if allow_new_adapters:
        missing = {k for k in missing if "lora_" not in k}
    unexpected = set(state) - set(model.state_dict())
    if missing or unexpected:
        raise ValueError(f"checkpoint {directory} does not fit the model (adapters {card_adapters(card)!r}): missing "
                         f"{sorted(missing)[:5]}, unexpected {sorted(unexpected)[:5]}")
    model.load_state_dict(state, strict=False)
    return card


def clip_values(outputs: TensorDict, index: torch.Tensor) -> TensorDict:
    """The outputs at each clip's ``value_index`` (``[B]``): its value under either convention."""
    return outputs[torch.arange(index.shape[0], device=index.device), index]


def trainable_parameters(model: nn.Module) -> dict[str, int]:
    """Trainable parameter counts by top-level part (``lora`` for the adapters)."""
    counts: dict[str, int] = {}
    for name, param in model.named_parameters():
        if param.requires_grad:
            part = "lora" if "lora_" in name else name.split(".")[0]
            counts[part] = counts.get(part, 0) + param.numel()
    return counts


def top_layer_targets(depth: int, layers: int) -> str:
    """LoRA targets (a full-match regex) of the attention and MLP projections of the top ``layers`` of a
    ``depth``-layer language model, none in the vision tower."""
    if not 1 <= layers <= depth:
        raise ValueError(f"lora_layers={layers} is invalid for a language model of {depth} layers; valid: 1..{depth}")
    indices = "|".join(str(i) for i in range(depth - layers, depth))
    return (rf".*language_model\.layers\.({indices})\.(self_attn\.(q_proj|k_proj|v_proj|o_proj)"
            r"|mlp\.(gate_proj|up_proj|down_proj))")


def is_lora_target(path: str) -> bool:
    return re.fullmatch(LORA_TARGETS, path) is not None

