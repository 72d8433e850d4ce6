"""Configs of the MA-VLCM (light: no torch import, so Hydra can compose them cheaply)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, ClassVar

from marl_vlcm.critics.modes import check_critic_mode, resolve_adapters
from marl_vlcm.envs.info import world_family  # noqa: F401  (re-exported)

# what MAPPO trains of a VLCM critic (``critic.mode``, :mod:`marl_vlcm.critics.modes`): the backbone never trains
CRITIC_MODES = ("frozen", "head", "lora")
ATTENTION = ("sdpa", "eager")
# the modular backbone's parts (:mod:`marl_vlcm.critics.vlcm.modular`)
VISION_PARTS = ("backbone", "efficientnet-lite0")
TEXT_PARTS = ("backbone", "minilm")
VISION_CUTS = tuple(f"stage{i}" for i in range(1, 8)) + ("head",)


def check_parts(vision: str, text: str, vision_cut: str, vision_tokens: int, vision_resolution: int) -> None:
    """A ``ValueError`` naming a bad part choice and the valid ones."""
    if vision not in VISION_PARTS:
        raise ValueError(f"model.vision={vision!r} is invalid; valid: {', '.join(VISION_PARTS)}")
    if text not in TEXT_PARTS:
        raise ValueError(f"model.text={text!r} is invalid; valid: {', '.join(TEXT_PARTS)}")
    if vision_cut not in VISION_CUTS:
        raise ValueError(f"model.vision_cut={vision_cut!r} is invalid; valid: {', '.join(VISION_CUTS)}")
    if vision_tokens < 1 or math.isqrt(vision_tokens) ** 2 != vision_tokens:
        raise ValueError(f"model.vision_tokens={vision_tokens} is invalid; valid: a square number of tokens per "
                         "frame (1, 4, 9, 16, ...)")
    if vision_resolution < 16:
        raise ValueError(f"model.vision_resolution={vision_resolution} is invalid; valid: >= 16 px")


@dataclass
class VlcmModelConfig:
    """Architecture of the MA-VLCM.

    Attributes:
        backbone: ``tiny``, ``tiny-4tok`` (16 px patches: a quarter of ``tiny``'s visual tokens),
            ``llava-onevision-0.5b``, ``llava-next-video-7b``, a hub id or a directory.
        backbone_revision: the hub revision (branch, tag or commit) of the backbone; checkpoints record the
            commit they were trained on, so a reloaded model gets the same weights.
        adapters: what the model carries beside its own modules (graph, projection, embeddings and heads,
            which always train in pretraining): ``none`` (the backbone as it is) or ``lora`` (LoRA adapters in
            the VLM, trained too). See :mod:`marl_vlcm.critics.modes`.
        mode: deprecated (``frozen`` -> ``adapters=none``, ``lora`` -> ``adapters=lora``): ``None``.
        lora_rank / lora_alpha / lora_dropout: LoRA settings (the paper's r=16, alpha=32).
        lora_layers: put adapters in the top ``lora_layers`` layers of the language model only (and none in
            the vision tower); ``None``: in every layer of both, as in the paper.
        gat_hidden: width of the graph module (the paper's 256); gat_layers / gat_heads: its depth and heads.
        max_steps: longest clip (time embeddings); clips up to 64 + 32 steps.
        obs_width / action_width: per-agent observation / action features the node encoders take
            (the observation without its slots of the other agents; narrower inputs are zero-padded; one
            encoder per world family).
        edge_width: relative features per pair of agents (offset, distance, relative heading and velocity)
            the edge encoders take (narrower ones are zero-padded; one encoder per world family).
        time_left: give every node the steps left before the episode's time limit (clips' ``time_left``,
            scaled by 1/500 and capped at 1): the return-to-go of a time-limited episode depends on it
            (Pardo et al., 2018, "Time limits in reinforcement learning") and no frame shows it.
        input_norm: standardise the graph's node features per world family with the training data's
            mean and std, and its edge features likewise (set at the start of pretraining, saved with the model):
            RWARE's grid coordinates reach 19 beside one-hot features, Offroad's features lie within about 1.
        graph: the graph module over the agents' states (``False``: the no-GAT ablation, whose ``<OBS>_t``
            tokens are only the learned ``<OBS>`` and time embeddings, so the VLM reads frames and prompt
            alone, and the value head has no skip from ``h_t``).
        dtype: ``fp32`` or ``bf16`` weights of the backbone (bf16 on GPU).
        gradient_checkpointing: recompute the LM's activations in backward (saves memory).
        vision: the vision part (:mod:`marl_vlcm.critics.vlcm.modular`): ``backbone`` (the backbone's own tower)
            or ``efficientnet-lite0`` (ImageNet weights, frozen, features cached per frame; the
            ``[pretrained]`` extra).
        vision_resolution / vision_cut / vision_tokens: ``efficientnet-lite0``'s input side in px, where the
            tower is cut (``stage1`` .. ``stage7``, or ``head``: all of it, 1,280 channels) and the visual tokens
            per frame (its map average-pooled to a square grid).
        text: the text part: ``backbone`` (the backbone's tokenizer and embeddings) or ``minilm`` (a frozen
            all-MiniLM-L6-v2, token states encoded sentence by sentence and clause by clause, each kept; the
            ``[pretrained]`` extra).
        film: FiLM conditioning of the visual tokens by the prompt (a learned scale and shift per channel).
        film_obs: FiLM of the graph's per-step agent features by the prompt too, which the ``<OBS>_t`` tokens
            and the heads read (so the prompt's words can act on where the agents are, as a constraint code
            concatenated to an MLP's input does); needs ``graph=true``.
    """

    backbone: str = "tiny"
    backbone_revision: str | None = None
    adapters: str = "none"
    mode: str | None = None
    lora_rank: int = 16
    lora_alpha: int = 32
    lora_dropout: float = 0.0
    lora_layers: int | None = None
    gat_hidden: int = 256
    gat_layers: int = 2
    gat_heads: int = 4
    max_steps: int = 128
    obs_width: int = 96
    action_width: int = 8
    edge_width: int = 8
    families: list[str] = field(default_factory=lambda: ["rware", "offroad"])
    time_left: bool = True
    input_norm: bool = True
    graph: bool = True
    dtype: str = "fp32"
    gradient_checkpointing: bool = False
    vision: str = "backbone"
    vision_resolution: int = 32
    vision_cut: str = "stage5"
    vision_tokens: int = 4
    text: str = "backbone"
    film: bool = False
    film_obs: bool = False

    def __post_init__(self) -> None:
        self.adapters, self.mode = resolve_adapters(self.adapters, self.mode), None
        check_parts(self.vision, self.text, self.vision_cut, self.vision_tokens, self.vision_resolution)
        from marl_vlcm.critics.vlcm.parts import PARTS, check_installed

        for key, name in (("model.vision", self.vision), ("model.text", self.text)):
            if name in PARTS:
                check_installed(name, key)
        if self.lora_layers is not None and self.lora_layers < 1:
            raise ValueError(f"lora_layers={self.lora_layers} is invalid; valid: a number of layers >= 1, "
                             "or None (all)")
        if self.dtype not in ("fp32", "bf16"):
            raise ValueError(f"dtype={self.dtype!r} is invalid; valid: fp32, bf16")
        if self.film_obs and not self.graph:
            raise ValueError("model.film_obs=true needs the graph's agent features; valid with model.graph=false: "
                             "model.film_obs=false")


@dataclass
class VlcmCriticConfig:
    """``critic=vlcm``: a pretrained MA-VLCM as MAPPO's centralized critic, served in-process.

    Attributes:
        name: registry name.
        algorithm_settings: (a class constant, not a field) what MAPPO must use with this critic, which
            ``critic=vlcm`` sets in ``train`` (:func:`marl_vlcm.critics.registry.critic_option`): the VLCM
            predicts discounted returns on its dataset's scale, so PopArt value normalisation is off
            (:meth:`VlcmCritic.check_algorithm` refuses ``algorithm.value_norm=true`` given on the command line).
        checkpoint: a ``marl-vlcm pretrain`` checkpoint directory (``None``: an untrained model from
            ``model``, for smoke tests only). Must be trained on ``causal`` clips with ``previous`` actions.
        mode: what MAPPO trains (the backbone's own weights never train; the visual tokens are computed once
            per batch, without gradient, in every mode):

            - ``frozen``: nothing; the loss reads back the values of the batch's valuation pass.
            - ``head``: the value and interval heads only, on the features ``[Phi, h]`` the valuation pass
              computed and kept per state, so an epoch costs a head forward and backward: the value head on
              MAPPO's value loss, the interval head on a pinball loss against the value targets
              (:meth:`VlcmCritic.auxiliary_loss`, logged as ``loss_critic_auxiliary``).
            - ``lora``: LoRA adapters in the language model (``lora_layers``), the heads, and the graph
              module with the ``<OBS>`` embedding when ``train_graph``; the loss recomputes the windows of
              its minibatch with gradient.
        lora_layers: ``lora`` mode: adapters in the top ``lora_layers`` LM layers only (``None``: every layer,
            and the vision tower, as the pretrained LoRA model has them). The adapters of a LoRA checkpoint
            below them are merged into their base weights and stay fixed.
        train_graph: ``lora`` mode: whether the graph module and the ``<OBS>`` embedding (``W_proj``,
            ``<OBS>`` and time embeddings) train. They feed the LM's first layer, so training them needs the
            full recompute of every layer: ``True`` with ``lora_layers`` below the LM's depth is refused.
            ``None``: trained with adapters in every layer (``lora_layers=None``), frozen otherwise.
        layer_cache: ``lora`` mode with a frozen graph: the valuation pass keeps, per window, the hidden
            states entering the first layer with adapters (and the graph's ``h``), and the loss recomputes
            only the layers from there and the heads (equal to the full recompute to float error).
            ``False``: the loss recomputes every layer from the embeddings (the reference it is tested on).
        lr: learning rate of the trainable critic parameters (``head`` and ``lora`` modes).
        backbone: load the backbone from here instead of the checkpoint's (a local copy).
        model: the architecture when there is no checkpoint.
        horizon: clip length when there is no checkpoint (else the checkpoint's).
        bev_resolution: side of the BEV frames the env renders for the critic (at the vision tower's input
            size, 64 px for ``tiny`` and ``tiny-4tok``, frames are not resized).
        window_batch: windows per forward.
        frame_batch: frames per vision-tower call in the valuation pass.
        attn_implementation: the backbone's attention kernels (``sdpa``: PyTorch's fused attention;
            ``eager``: the plain matmul-softmax, for comparison).
    """

    algorithm_settings: ClassVar[dict[str, Any]] = {"value_norm": False}
    MODES: ClassVar[tuple[str, ...]] = CRITIC_MODES

    name: str = "vlcm"
    checkpoint: str | None = None
    mode: str = "frozen"
    lr: float = 1e-4
    backbone: str | None = None
    model: VlcmModelConfig = field(default_factory=VlcmModelConfig)
    horizon: int = 32
    bev_resolution: int = 64
    window_batch: int = 16
    lora_layers: int | None = None
    train_graph: bool | None = None
    layer_cache: bool = True
    frame_batch: int = 256
    attn_implementation: str = "sdpa"

    def __post_init__(self) -> None:
        check_critic_mode(self.name, self.mode, self.MODES)
        if self.mode != "lora" and (self.lora_layers is not None or self.train_graph):
            raise ValueError(f"critic.lora_layers={self.lora_layers} / critic.train_graph={self.train_graph} are "
                             f"read in critic.mode=lora only; critic.mode={self.mode!r} trains "
                             f"{'nothing' if self.mode == 'frozen' else 'the value head'} (leave them unset)")
        if self.lora_layers is not None and self.lora_layers < 1:
            raise ValueError(f"critic.lora_layers={self.lora_layers} is invalid; valid: a number of LM layers >= 1, "
                             "or null (all)")
        for name in ("window_batch", "frame_batch"):
            if getattr(self, name) < 1:
                raise ValueError(f"critic.{name}={getattr(self, name)} is invalid; valid: >= 1")
        if self.attn_implementation not in ATTENTION:
            raise ValueError(f"critic.attn_implementation={self.attn_implementation!r} is invalid; valid: "
                             f"{', '.join(ATTENTION)}")

    @property
    def trains_graph(self) -> bool:
        """Whether MAPPO trains the graph module and the ``<OBS>`` embedding (``train_graph``, resolved)."""
        if self.mode != "lora":
            return False
        return self.lora_layers is None if self.train_graph is None else self.train_graph

    def check(self) -> None:
        """Before any work: positive ``lr``, ``horizon`` and sizes and, when set, a ``checkpoint`` that is an
        MA-VLCM checkpoint fit to be MAPPO's critic (causal clips, previous actions, finite weights)."""
        from marl_vlcm.validation import check_positive

        check_positive("critic.lr", self.lr, "learning rate")
        for key in ("horizon", "bev_resolution", "window_batch"):
            check_positive(f"critic.{key}", getattr(self, key), "int")
        if self.checkpoint is not None:
            from marl_vlcm.critics.checkpoint import check_mappo_checkpoint

            check_mappo_checkpoint(self.checkpoint)

    def env_kwargs(self) -> dict:
        """What the env must emit for this critic: BEV frames, the graph and the episode seed."""
        return {"bev_resolution": self.bev_resolution}


def model_config(card: dict, **overrides) -> VlcmModelConfig:
    """The :class:`VlcmModelConfig` of a checkpoint card, in today's words (a legacy ``model.mode`` is its
    ``model.adapters``, :mod:`marl_vlcm.critics.modes`; cards written before ``time_left`` or ``input_norm``
    existed describe models without them)."""
    from marl_vlcm.critics.modes import legacy_model_dict

    return VlcmModelConfig(**{"time_left": False, "input_norm": False, **legacy_model_dict(card["model"]),
                              **overrides})
