"""The MA-VLCM's pretraining recipe (``marl-vlcm pretrain``, the default critic of the job): its config, the
checks it runs before anything is written, and the run (:class:`~marl_vlcm.critics.vlcm.trainer.VlcmTrainer`;
``torchrun`` for DDP)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm.critics.vlcm.config import VlcmModelConfig
from marl_vlcm.data import ClipConfig
from marl_vlcm.io import atomic_path
from marl_vlcm.metrics_logger import LoggerConfig

TARGETS = ("td", "mc")


@dataclass
class VlcmDataConfig:
    """Attributes:
        train: dataset directories (or split directories holding several) to train on.
        calibration: datasets of the split-conformal calibration of the interval head (empty: none).
        clip: how clips are cut; ``clip.convention`` is saved with the checkpoint (``causal`` for a
            MAPPO critic, ``forward`` for the paper's protocol); ``clip.seed`` (shard order, anchors,
            shuffling) is the run's ``seed`` unless set.
        workers: dataloader worker processes (per stream).
        streams: data-parallel streams the training shards are split into (``None``: one per process).
            Every optimizer step takes the same number of micro-batches from each stream, and each process
            reads only its own streams (``rank, rank + W, ...``), so a run gives the same steps on any
            number of processes dividing ``streams``: set it to resume on another world size, or to
            reproduce a multi-process run on one. Saved with the trainer state.
    """

    train: list[str] = field(default_factory=lambda: ["runs/data/id-seed0"])
    calibration: list[str] = field(default_factory=list)
    clip: ClipConfig = field(
        default_factory=lambda: ClipConfig(convention="causal", actions="previous", seed="${seed}"))
    workers: int = 1
    streams: int | None = None


@dataclass
class VlcmPretrainConfig:
    """``marl-vlcm pretrain`` (``critic=vlcm``, the default).

    Attributes:
        model: the architecture; ``model.adapters`` is what pretraining adds to the backbone (``none`` or
            ``lora``: :mod:`marl_vlcm.critics.modes`; the graph, projection, embeddings and heads train in both).
        target: ``td`` (EMA-bootstrapped H-step return, the paper's) or ``mc`` (Monte-Carlo return).
        ema: smoothing ``alpha`` of the target parameters.
        con_weight: ``lambda`` of ``L_con`` (ranking + latent terms).
        rank_margin / latent_margin: margins of the ranking (normalised return units) and latent (cosine) terms.
        step_loss_weight: weight of the per-step Monte-Carlo regression on every step of causal clips.
        interval_weight: weight of the interval head's pinball loss; coverage: target of its calibration.
        lr / weight_decay / warmup_steps / min_lr_ratio: AdamW with linear warm-up and cosine decay.
        batch_size: effective batch (clips per optimizer step) = micro_batch x accumulation x processes.
        steps: optimizer steps; checkpoint_every: steps between checkpoints; resume: continue run_dir (on the
            same data: the manifests' sha256 recorded at the start must match).
        overwrite: replace the run in ``run_dir`` (its trainer state, checkpoint, summary and logs are removed
            first); without ``resume`` or ``overwrite`` a ``run_dir`` holding a run is refused.
        stats_clips: training clips whose returns set the value head's shift and scale.
        time_limit_s: stop (with a checkpoint) after this much training wall-clock (``None``: no limit).
        seed: seeds the trainable parameters' initialisation and (``data.clip.seed``) the clip stream.
    """

    model: VlcmModelConfig = field(default_factory=VlcmModelConfig)
    data: VlcmDataConfig = field(default_factory=VlcmDataConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    target: str = "td"
    ema: float = 0.99
    con_weight: float = 0.1
    rank_margin: float = 0.05
    latent_margin: float = 0.5
    step_loss_weight: float = 0.5
    interval_weight: float = 0.5
    coverage: float = 0.9
    calibration_clips_per_episode: int = 8
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 20
    min_lr_ratio: float = 0.1
    max_grad_norm: float = 1.0
    batch_size: int = 32
    micro_batch: int = 8
    steps: int = 200
    checkpoint_every: int = 50
    stats_clips: int = 512
    time_limit_s: float | None = None
    seed: int = 0
    device: str = "cpu"
    threads: int | None = None
    resume: bool = False
    overwrite: bool = False
    run_dir: str = "runs/pretrain/${model.backbone}-${model.adapters}-seed${seed}"

    def __post_init__(self) -> None:
        if self.target not in TARGETS:
            raise ValueError(f"target={self.target!r} is invalid; valid: {', '.join(TARGETS)}")
        if not 0.0 <= self.ema < 1.0:
            raise ValueError(f"ema={self.ema!r} is invalid: expected a float in [0, 1)")
        if not 0.0 < self.coverage < 1.0:
            raise ValueError(f"coverage={self.coverage!r} is invalid: expected a float in (0, 1)")

    def validate(self) -> None:
        """Fail before any work (and before the CLI writes ``config.yaml``) on a value out of range, a device,
        backbone or dataset that does not exist, or a ``resume=true`` without a matching trainer state and data.
        The run directory is checked by the CLI and by the ``pretrain`` job (:mod:`marl_vlcm.run_dir`)."""
        validate(self)

    def run(self) -> dict[str, Any]:
        """Pretrain (:class:`~marl_vlcm.critics.vlcm.trainer.VlcmTrainer`); rank 0 writes ``summary.json``
        and ``losses.png``."""
        return run(self)


def validate(cfg: VlcmPretrainConfig) -> None:
    """:meth:`VlcmPretrainConfig.validate`."""
    from marl_vlcm.critics.vlcm.backbones import check_backbone
    from marl_vlcm.data import dataset_dirs
    from marl_vlcm.nn import check_device
    from marl_vlcm.precision import resolve_precision
    from marl_vlcm.validation import check_interval, check_non_negative, check_positive, check_seed

    check_seed("seed", cfg.seed)
    for key in ("steps", "checkpoint_every", "batch_size", "micro_batch", "stats_clips",
                "calibration_clips_per_episode"):
        check_positive(key, getattr(cfg, key), "int")
    if cfg.batch_size % cfg.micro_batch:
        raise ValueError(f"batch_size={cfg.batch_size} is invalid: expected a multiple of "
                         f"micro_batch={cfg.micro_batch}")
    check_positive("lr", cfg.lr, "learning rate")
    check_positive("max_grad_norm", cfg.max_grad_norm)
    for key in ("weight_decay", "warmup_steps", "con_weight", "rank_margin", "latent_margin", "step_loss_weight",
                "interval_weight"):
        check_non_negative(key, getattr(cfg, key))
    check_interval("min_lr_ratio", cfg.min_lr_ratio, 0.0, 1.0, low_open=False, high_open=False)
    check_non_negative("data.workers", cfg.data.workers)
    if cfg.data.streams is not None:
        check_positive("data.streams", cfg.data.streams, "int")
    if cfg.time_limit_s is not None:
        check_positive("time_limit_s", cfg.time_limit_s)
    if not cfg.data.train:
        raise ValueError("data.train=[] is invalid: expected at least one dataset directory")
    dataset_dirs(list(cfg.data.train))
    if cfg.data.calibration:
        dataset_dirs(list(cfg.data.calibration))
    check_device(cfg.device)
    check_backbone(cfg.model.backbone)
    resolve_precision(cfg.model.dtype, cfg.device, key="model.dtype")  # warns where bf16 would be emulated
    if cfg.resume:
        from marl_vlcm.critics.vlcm.trainer import check_resume

        check_resume(cfg)


def run(cfg: VlcmPretrainConfig) -> dict[str, Any]:
    """:meth:`VlcmPretrainConfig.run`."""
    import torch

    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    if cfg.threads:
        torch.set_num_threads(cfg.threads)
    trainer = VlcmTrainer(cfg)
    result = trainer.train()
    if trainer.dist.rank == 0:
        with atomic_path(Path(cfg.run_dir) / "summary.json") as tmp:
            tmp.write_text(json.dumps({**result, "history": trainer.history}, indent=1))
        from marl_vlcm.plots import plot_losses

        plot_losses(trainer.history, Path(cfg.run_dir) / "losses.png")
    return result
