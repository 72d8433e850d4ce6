"""Pretraining of the MA-VLCM: ``L_value + lambda L_con`` (+ the interval head's pinball loss) with TD
targets bootstrapped by an EMA copy of the trainable parameters.

Data parallelism: PyTorch's ``DistributedDataParallel`` (gloo on CPU, nccl on GPU, launched by ``torchrun``
on one node or several), which all-reduces gradient buckets while backward runs and skips the all-reduce on
gradient-accumulation micro-steps (``no_sync``). The training shards are split into ``data.streams`` streams
(``split_shards``); a process reads and decodes only its own streams, and every optimizer step takes the
same number of micro-batches from each stream. So a run on ``W`` processes takes the optimizer steps of a
1-process run with the same effective batch and streams (tested, also across two ``torchrun`` nodes), and a
run resumes on any world size dividing its streams. Rank 0 writes the checkpoints. Resume replays each
stream up to its saved position.

Checkpoints are written only for parameters known to be good: finite, and with a finite loss on the
next micro-batch of the stream (evaluated before the checkpoint is written, RNG untouched). The trainer
state (``trainer_state.pt``, one atomic file) holds the trainable tensors too, so a kill between it and
the critic directory never leaves the two out of step: resume reads the state and rewrites the critic.
"""

from __future__ import annotations

import contextlib
import math
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch
from torch.func import functional_call
from tqdm import tqdm

from marl_vlcm.checkpoint import (
    config_differences,
    default_values,
    load_checkpoint,
    non_finite_tensors,
    save_checkpoint,
)
from marl_vlcm.critics.checkpoint import read_card
from marl_vlcm.critics.modes import legacy_model_dict
from marl_vlcm.critics.vlcm.backbones import is_built, tiny_corpus_sha256
from marl_vlcm.critics.vlcm.losses import (
    conformal_margin,
    latent_contrastive_loss,
    pinball_loss,
    ranking_loss,
    value_loss,
)
from marl_vlcm.critics.vlcm.model import QUANTILES, VisionLanguageCritic, clip_values, load_weights, save_critic
from marl_vlcm.data import ClipDataset, collate_clips, dataset_dirs, shard_urls
from marl_vlcm.io import read_json, remove_stale_temps

CHECKPOINT, TRAINER_STATE = "checkpoint", "trainer_state.pt"
# Config fields a resumed pretraining may change; every other one must equal the saved run's.
# micro_batch and data.streams may change with the world size (the effective batch stays batch_size, and
# data.streams is checked against the saved streams on its own: None takes the saved value)
RESUME_MAY_CHANGE = ("steps", "checkpoint_every", "time_limit_s", "logger", "device", "threads", "resume", "overwrite",
                     "run_dir",
                     "data.workers", "data.calibration", "coverage", "calibration_clips_per_episode", "micro_batch",
                     "data.streams")


def model_label(model) -> str:
    """``backbone[+parts][+film]/adapters`` of a model config (the progress bar's name of the run)."""
    parts = [p for p in (model.vision, model.text) if p != "backbone"]
    parts += [name for name, on in (("film", model.film), ("film-obs", model.film_obs)) if on]
    return "+".join([model.backbone, *parts]) + f"/{model.adapters}"


def best_levels(dirs: list[str]) -> dict[str, int]:
    """Per world, the index of its best policy level (the contrastive positives)."""
    best: dict[str, int] = {}
    for d in dirs:
        manifest = read_json(Path(d) / "manifest.json")
        best[manifest["world"]] = max(best.get(manifest["world"], 0), len(manifest["levels"]) - 1)
    return best


def data_fingerprint(dirs: list[str]) -> dict[str, str]:
    """``{dataset directory: sha256 of its manifest.json}``: the manifest lists every shard's sha256, so equal
    fingerprints mean the same training data."""
    import hashlib

    return {d: hashlib.sha256((Path(d) / "manifest.json").read_bytes()).hexdigest() for d in dirs}


def check_resume(cfg) -> dict[str, Any]:
    """The trainer state ``resume=true`` continues from; a ``ValueError`` when there is none, when its
    saved config differs from ``cfg`` in a field outside :data:`RESUME_MAY_CHANGE` (listing them), or when
    the training data at its paths is not the data it was trained on (naming both manifests' sha256)."""
    path = Path(cfg.run_dir) / TRAINER_STATE
    if not path.is_file():
        raise ValueError(f"resume=true but {path} does not exist: nothing to resume (drop resume=true to "
                         "start a new run)")
    state = load_checkpoint(path)
    if "config" in state:
        saved = dict(state["config"])  # a run begun before ``model.adapters``: its ``model.mode`` in today's words
        saved["model"] = {**legacy_model_dict(saved.get("model", {})), "mode": None}
        differences = config_differences(saved, asdict(cfg), RESUME_MAY_CHANGE, default_values(cfg))
        if differences:
            raise ValueError(f"resume=true: the config differs from the one {path} was trained with in "
                             f"{len(differences)} field(s) that must match: " + "; ".join(differences)
                             + f" (fields that may change on resume: {', '.join(RESUME_MAY_CHANGE)})")
    if "data_sha256" in state:
        now = data_fingerprint(dataset_dirs(list(cfg.data.train)))
        saved = state["data_sha256"]
        changed = [f"{d}: manifest sha256 {saved.get(d, '<absent>')} at the start, {now.get(d, '<absent>')} now"
                   for d in sorted(set(saved) | set(now)) if saved.get(d) != now.get(d)]
        if changed:
            raise ValueError(f"resume=true: the training data differs from the data {path} was trained on: "
                             + "; ".join(changed) + ". Resume on the data the run began with, or start a new run "
                             "(another run_dir, or overwrite=true)")
    return state


class Distributed:
    """Rank and world size from ``torchrun``'s environment; initialises the process group when > 1."""

    def __init__(self, device: str) -> None:
        self.world_size = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = torch.device(device)
        if self.device.type == "cuda" and self.device.index is None and self.world_size > 1:
            self.device = torch.device("cuda", self.local_rank)  # one GPU per process of the node
            torch.cuda.set_device(self.device)
        if self.world_size > 1 and not torch.distributed.is_initialized():
            torch.distributed.init_process_group("nccl" if self.device.type == "cuda" else "gloo")

    def gather(self, value: int) -> list[int]:
        """``value`` of every rank, in rank order."""
        if self.world_size == 1:
            return [value]
        out: list[Any] = [None] * self.world_size
        torch.distributed.all_gather_object(out, value)
        return out


class LossModule(torch.nn.Module):
    """The trainer's loss as a module over the model's parameters: what ``DistributedDataParallel`` wraps
    (its output tuple holds the loss tensor, from which DDP finds the parameters a batch did not use)."""

    def __init__(self, trainer: "VlcmTrainer") -> None:
        super().__init__()
        self.model = trainer.model
        self._trainer = [trainer]  # a list: not a sub-module

    def forward(self, batch) -> tuple[torch.Tensor, dict[str, float]]:
        return self._trainer[0].loss(batch)


class VlcmTrainer:
    """Runs ``marl-vlcm pretrain`` (see :class:`marl_vlcm.critics.vlcm.pretrain.VlcmPretrainConfig`)."""

    def __init__(self, cfg) -> None:
        self.cfg = cfg
        self.dist = Distributed(cfg.device)
        self.run_dir = Path(cfg.run_dir)
        self.device = self.dist.device
        if cfg.batch_size % (cfg.micro_batch * self.dist.world_size):
            raise ValueError(f"batch_size={cfg.batch_size} is invalid: expected a multiple of micro_batch x processes "
                             f"= {cfg.micro_batch} x {self.dist.world_size}")
        self.accumulation = cfg.batch_size // (cfg.micro_batch * self.dist.world_size)
        self.dirs = dataset_dirs(list(cfg.data.train))
        self.data_sha256 = data_fingerprint(self.dirs)  # what the weights are trained on (saved, checked on resume)
        self.streams = self._streams()
        self.best = best_levels(self.dirs)
        torch.manual_seed(cfg.seed)
        self.model = VisionLanguageCritic(cfg.model).to(self.device)
        self.names = [n for n, p in self.model.named_parameters() if p.requires_grad]
        self.params = [p for p in self.model.parameters() if p.requires_grad]
        for param in self.params:  # dense zero gradients: every rank all-reduces the same tensors
            param.grad = torch.zeros_like(param)
        self.optimizer = torch.optim.AdamW(self.params, lr=cfg.lr, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, self._lr_factor)
        self.ema = {n: p.detach().clone() for n, p in zip(self.names, self.params)}
        self.step = 0
        self.history: list[dict[str, float]] = []
        self.logger = None
        self._peeked = None  # a micro-batch taken from the stream to check a checkpoint's loss
        if self.dist.rank == 0:
            if cfg.overwrite and not cfg.resume:  # nothing of the replaced run may pass for this one's
                from marl_vlcm.run_dir import clear_for_overwrite

                clear_for_overwrite("pretrain", self.run_dir)
            remove_stale_temps(self.run_dir)  # temp files and directories of a killed run
        if cfg.resume:
            self._load()  # checks that the data is the data the run began on
        elif self.dist.rank == 0:  # the other ranks get the statistics (buffers) from rank 0 below
            self._set_statistics()
        self.datasets: list[ClipDataset] = []
        self.learner: torch.nn.Module = LossModule(self)
        if self.dist.world_size > 1:
            for buffer in self.model.buffers():  # value and input statistics, set from the data on rank 0
                torch.distributed.broadcast(buffer, src=0)
            # DDP broadcasts rank 0's parameters; gradients of parameters a batch leaves unused (another
            # family's encoder) are reduced as zeros
            self.learner = torch.nn.parallel.DistributedDataParallel(
                self.learner, device_ids=[self.device] if self.device.type == "cuda" else None,
                find_unused_parameters=True, broadcast_buffers=False)

    def _streams(self) -> int:
        """``data.streams`` (or the saved one on resume, else one per process), validated."""
        cfg, world = self.cfg, self.dist.world_size
        streams = cfg.data.streams or world
        state = self.run_dir / TRAINER_STATE
        if cfg.resume and state.exists():
            saved = load_checkpoint(state).get("streams", 1)
            if cfg.data.streams is not None and cfg.data.streams != saved:
                raise ValueError(f"data.streams={cfg.data.streams} is invalid on resume: {self.run_dir} was trained "
                                 f"with data.streams={saved}")
            streams = saved
        per_step = cfg.batch_size // cfg.micro_batch
        if streams < 1 or streams % world or per_step % streams:
            raise ValueError(f"data.streams={streams} is invalid with {world} process(es) and batch_size / micro_batch "
                             f"= {per_step}: expected a multiple of the processes that divides {per_step}")
        shards = len(shard_urls(self.dirs))
        if streams > shards:
            raise ValueError(f"data.streams={streams} is invalid: {self.dirs} hold {shards} shard(s), and every "
                             f"stream needs one; use at most {shards} streams")
        return streams

    # -- schedule and statistics ---------------------------------------------------------------------
    def _lr_factor(self, step: int) -> float:
        cfg = self.cfg
        if step < cfg.warmup_steps:
            return (step + 1) / cfg.warmup_steps
        progress = (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps)
        return cfg.min_lr_ratio + (1 - cfg.min_lr_ratio) * 0.5 * (1 + math.cos(math.pi * min(1.0, progress)))

    def _set_statistics(self) -> None:
        """Shift/scale of the value outputs per world family, from the Monte-Carlo returns of up to
        ``stats_clips`` training clips of each family (two per episode, over every shard), and of the
        graph's node and edge features from the same clips (``model.input_norm``)."""
        clip_cfg = self._clip_config(frames=False, bootstrap=False, shuffle_buffer=0, clips_per_episode=2)
        clips: dict[int, list[dict]] = {}
        for clip in ClipDataset(self.dirs, clip_cfg, rank=0, world_size=1):
            family = int(self.model.family_index([clip["world"]])[0])
            if len(clips.setdefault(family, [])) < self.cfg.stats_clips:
                clips[family].append(clip)
        graph = self.model.graph
        for family, items in clips.items():
            values = torch.tensor([float(clip["mc_return"]) for clip in items])
            self.model.value_shift[family] = float(values.mean())
            self.model.value_scale[family] = max(float(values.std()) if len(values) > 1 else 1.0, 1e-3)
            if graph is not None and graph.input_norm:
                batch = collate_clips(items)
                inputs = self.model.graph_inputs(batch)
                widths = set(inputs.node_columns)
                graph.set_input_statistics(inputs.families[0], inputs.nodes[inputs.agent_mask],
                                           inputs.edges[inputs.edge_mask], widths.pop() if len(widths) == 1 else 0)

    def _clip_config(self, **overrides: Any):
        from dataclasses import replace

        return replace(self.cfg.data.clip, **overrides)

    # -- data ----------------------------------------------------------------------------------------
    def micro_batches(self, skip: int):
        """This rank's micro-batches, after the first ``skip`` of the global order (stream ``s`` holds
        global micro-batches ``s, s + streams, ...``): round robin over its own streams."""
        mine = list(range(self.dist.rank, self.streams, self.dist.world_size))
        self.datasets = [ClipDataset(self.dirs, self.cfg.data.clip, rank=s, world_size=self.streams) for s in mine]
        self.dataset = self.datasets[0]
        iterators = [self._stream(dataset, skip // self.streams) for dataset in self.datasets]
        while True:
            for iterator in iterators:
                yield next(iterator)

    def _stream(self, dataset: ClipDataset, skip: int):
        """One stream's micro-batches, epoch after epoch, after its first ``skip``."""
        loader = torch.utils.data.DataLoader(dataset, batch_size=self.cfg.micro_batch,
                                             num_workers=self.cfg.data.workers,
                                             collate_fn=collate_clips, drop_last=True)
        index, epoch = 0, 0
        while True:
            dataset.set_epoch(epoch)
            produced = False
            for batch in loader:
                produced = True
                if index >= skip:
                    yield batch.to(self.device)
                index += 1
            if not produced:
                raise ValueError(f"the training data {self.dirs} (stream {dataset.rank} of {self.streams}) yield no "
                                 f"batch of {self.cfg.micro_batch} clips")
            epoch += 1

    # -- loss ----------------------------------------------------------------------------------------
    def targets(self, batch) -> torch.Tensor:
        """The regression target in return units: TD ``G^(H) + gamma^H (1 - rho) Vbar(tau_{t+H})`` or MC."""
        cfg = self.cfg
        if cfg.target == "mc":
            return batch["mc_return"]
        with torch.no_grad():
            boot = functional_call(self.model, self.ema, (batch["bootstrap"],), strict=False)
            boot_value = clip_values(boot, batch["bootstrap", "value_index"])["value"]
        discount = cfg.data.clip.gamma ** cfg.data.clip.horizon
        return batch["return_h"] + discount * (~batch["terminal"]).float() * boot_value

    def loss(self, batch) -> tuple[torch.Tensor, dict[str, float]]:
        cfg, model = self.cfg, self.model
        out = model(batch)
        last = clip_values(out, batch["value_index"])
        worlds = batch.get_non_tensor("world")
        family = model.family_index(worlds)
        shift, scale = model.value_shift[family], model.value_scale[family]
        target = (self.targets(batch) - shift) / scale
        terms = {"value": value_loss(last["raw_value"], target)}
        if cfg.data.clip.convention == "causal" and cfg.step_loss_weight > 0:  # every step sees only its past
            valid = batch["valid"]
            step_target = (batch["step_mc_return"] - shift[:, None]) / scale[:, None]
            terms["steps"] = cfg.step_loss_weight * value_loss(out["raw_value"][valid], step_target[valid])
        positive = batch["level"] == torch.tensor([self.best.get(w, -1) for w in worlds], device=self.device)
        terms["rank"] = cfg.con_weight * ranking_loss(last["raw_value"], target, worlds, cfg.rank_margin)
        terms["latent"] = cfg.con_weight * latent_contrastive_loss(last["embedding"], positive, worlds,
                                                                   cfg.latent_margin)
        mc = (batch["mc_return"] - shift) / scale
        quantiles = (last["quantiles"] - shift[:, None]) / scale[:, None]
        terms["interval"] = cfg.interval_weight * pinball_loss(quantiles, mc, QUANTILES)
        total = sum(terms.values())
        return total, {f"loss/{k}": float(v.detach()) for k, v in terms.items()}

    # -- loop ----------------------------------------------------------------------------------------
    def train(self) -> dict[str, Any]:
        cfg = self.cfg
        if self.dist.rank == 0:
            from marl_vlcm.metrics_logger import MetricsLogger

            variant = f"{cfg.model.backbone}-{cfg.model.adapters}".replace("/", "-")
            self.logger = MetricsLogger(self.run_dir, cfg.logger, asdict(cfg), resume_step=self.step or None,
                                        job="pretrain", name=f"pretrain-{variant}-seed{cfg.seed}",
                                        group=f"pretrain-{variant}",
                                        tags=["pretrain", cfg.model.backbone, cfg.model.adapters, f"seed{cfg.seed}"])
        per_step = self.accumulation * self.dist.world_size
        stream = self.micro_batches(skip=self.step * per_step)
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"pretrain {model_label(cfg.model)}",
                   unit="step", disable=self.dist.rank != 0, dynamic_ncols=True)
        self.model.train()
        began = time.perf_counter()
        while self.step < cfg.steps:
            if cfg.time_limit_s is not None and time.perf_counter() - began > cfg.time_limit_s:
                print(f"time limit of {cfg.time_limit_s:.0f} s reached at step {self.step}")
                self.save(stream)
                break
            start = time.perf_counter()
            metrics: dict[str, float] = {}
            self.optimizer.zero_grad(set_to_none=False)
            for micro in range(self.accumulation):
                batch = self._next(stream)
                last = micro == self.accumulation - 1
                no_sync = self.learner.no_sync if self.dist.world_size > 1 and not last else contextlib.nullcontext
                with no_sync():  # DDP all-reduces (averaging over ranks) on the last micro-step only
                    loss, terms = self.learner(batch)
                    if not torch.isfinite(loss):
                        raise FloatingPointError(
                            f"non-finite loss ({float(loss.detach())}) at step {self.step} ({terms}); stopped. "
                            "The last "
                            f"good checkpoint is {self.run_dir / CHECKPOINT} (step {self._saved_step()})")
                    (loss / self.accumulation).backward()
                for k, v in terms.items():
                    metrics[k] = metrics.get(k, 0.0) + v / self.accumulation
            norm = torch.nn.utils.clip_grad_norm_(self.params, cfg.max_grad_norm)
            if not torch.isfinite(norm):
                self._peeked = None
                raise FloatingPointError(f"non-finite gradient norm at step {self.step}; stopped. The last good "
                                         f"checkpoint is {self.run_dir / CHECKPOINT} (step {self._saved_step()})")
            self.optimizer.step()
            self.scheduler.step()
            with torch.no_grad():
                for name, param in zip(self.names, self.params):
                    self.ema[name].lerp_(param.detach(), 1.0 - cfg.ema)
            self.step += 1
            seconds = time.perf_counter() - start
            metrics.update({"data/skipped_samples": sum(d.skipped_total for d in self.datasets),
                            "data/decoded_episodes": sum(d.decoded_total for d in self.datasets),
                            "grad_norm": float(norm),
                            "lr": self.scheduler.get_last_lr()[0], "time/s_per_step": seconds,
                            "time/clips_per_s": cfg.batch_size / seconds, "step": self.step})
            self.history.append(metrics)
            if self.logger:
                self.logger.log(metrics, step=self.step)
            bar.update(1)
            bar.set_postfix(loss=f"{sum(v for k, v in metrics.items() if k.startswith('loss/')):.3f}",
                            clips_s=f"{cfg.batch_size / seconds:.1f}")
            if self.step % cfg.checkpoint_every == 0 or self.step == cfg.steps:
                self.save(stream)
        bar.close()
        if cfg.data.calibration:
            self.calibrate()
        if self.logger:
            self.logger.log_artifact(self.run_dir / CHECKPOINT, "model")
            self.logger.close()
        decoded = self.dist.gather(sum(d.decoded_total for d in self.datasets))
        return {"steps": self.step, "train_wall_s": time.perf_counter() - began, "world_size": self.dist.world_size,
                "streams": self.streams, "decoded_episodes_per_rank": decoded,
                "final": self.history[-1] if self.history else {},
                "checkpoint": str(self.run_dir / CHECKPOINT)}

    @torch.no_grad()
    def calibrate(self) -> dict[str, float]:
        """Split-conformal margins of the interval head per world family, on the calibration data
        (saved with the model): coverage holds for each family, not only pooled."""
        cfg = self.cfg
        self.model.eval()
        self.model.conformal_margin.zero_()
        clip_cfg = self._clip_config(bootstrap=False, shuffle_buffer=0,
                                     clips_per_episode=cfg.calibration_clips_per_episode)
        loader = torch.utils.data.DataLoader(ClipDataset(dataset_dirs(list(cfg.data.calibration)), clip_cfg, rank=0,
                                                         world_size=1),
                                             batch_size=cfg.micro_batch, collate_fn=collate_clips)
        lower, upper, truth, family = [], [], [], []
        for batch in tqdm(loader, desc="calibrate", unit="batch", dynamic_ncols=True):
            last = clip_values(self.model(batch.to(self.device)), batch["value_index"])
            lower.append(last["lower"])
            upper.append(last["upper"])
            family.append(last["family"])
            truth.append(batch["mc_return"])
        lower, upper, truth, family = (torch.cat(x) for x in (lower, upper, truth, family))
        margins = {}
        for index, name in enumerate(cfg.model.families):
            mine = family == index
            if mine.any():
                margins[name] = conformal_margin(lower[mine], upper[mine], truth[mine], cfg.coverage)
                self.model.conformal_margin[index] = margins[name]
        if self.dist.rank == 0:
            save_critic(self.run_dir / CHECKPOINT, self.model, self._card())
        return margins

    # -- checkpoints ---------------------------------------------------------------------------------
    def _card(self) -> dict[str, Any]:
        clip = self.cfg.data.clip
        return {"convention": clip.convention, "horizon": clip.horizon, "gamma": clip.gamma, "actions": clip.actions,
                "target": self.cfg.target,
                **({"constant_prompt": clip.constant_prompt} if clip.constant_prompt is not None else {}),
                "step": self.step, "coverage": self.cfg.coverage, "worlds": sorted(self.best),
                "data": {"train": list(self.cfg.data.train), "calibration": list(self.cfg.data.calibration),
                         "manifest_sha256": dict(self.data_sha256)},
                "recipe": {key: getattr(self.cfg, key) for key in ("lr", "batch_size", "steps", "ema", "con_weight",
                                                                   "weight_decay", "warmup_steps", "seed")},
                **({"tokenizer_corpus_sha256": tiny_corpus_sha256()} if is_built(self.cfg.model.backbone) else {})}

    def _saved_step(self) -> int | None:
        try:
            return read_card(self.run_dir / CHECKPOINT)["step"]
        except FileNotFoundError:
            return None

    def _next(self, stream):
        """The next micro-batch of ``stream`` (the one :meth:`check_good` looked at, if any)."""
        batch, self._peeked = (self._peeked, None) if self._peeked is not None else (next(stream), None)
        return batch

    def check_good(self, stream=None) -> None:
        """Raise ``FloatingPointError`` unless the current parameters and EMA are finite and their loss on
        the stream's next micro-batch is finite (a state that trains on to NaN is not a good checkpoint).
        The micro-batch is kept for the next step and the RNG is restored, so training is unchanged."""
        saved = self._saved_step()
        where = f"at step {self.step}; checkpoint not written. " + (
            f"The last good checkpoint is {self.run_dir / CHECKPOINT} (step {saved})" if saved is not None
            else "No checkpoint was written before")
        bad = non_finite_tensors({n: p for n, p in zip(self.names, self.params)}) + non_finite_tensors(self.ema, "ema")
        loss = torch.zeros(())
        if not bad and stream is not None:
            self._peeked = self._next(stream)
            with torch.no_grad(), torch.random.fork_rng(devices=[self.device] if self.device.type == "cuda" else []):
                loss = self.loss(self._peeked)[0].detach().float().reshape(1)
        flag = torch.tensor([float(bool(bad) or not bool(torch.isfinite(loss).all()))], device=self.device)
        if self.dist.world_size > 1:  # every rank agrees
            torch.distributed.all_reduce(flag)
        if bad:
            raise FloatingPointError(f"non-finite parameters ({', '.join(bad[:4])}) {where}")
        if flag.item():
            raise FloatingPointError(f"non-finite loss ({float(loss.sum())}) at the parameters of step {self.step} "
                                     f"(on the next batch) {where}")

    def save(self, stream=None) -> None:
        """Checkpoint the current step (after :meth:`check_good`): the trainer state first (it holds the
        trainable tensors too), then the critic directory."""
        self.check_good(stream)
        if self.dist.rank != 0:
            return
        save_checkpoint(self.run_dir / TRAINER_STATE, {
            "step": self.step, "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
            "ema": self.ema, "torch_rng": torch.get_rng_state(), "history": self.history, "streams": self.streams,
            "model": {k: v.detach().cpu() for k, v in self.model.trainable_state_dict().items()},
            "config": asdict(self.cfg), "data_sha256": dict(self.data_sha256)})
        save_critic(self.run_dir / CHECKPOINT, self.model, self._card())

    def _load(self) -> None:
        path = self.run_dir / TRAINER_STATE
        state = check_resume(self.cfg)
        if "model" in state:  # the trainer state's own copy: the critic directory may lag behind it
            bad = non_finite_tensors(state["model"])
            if bad:
                raise ValueError(f"{path} holds non-finite tensors ({', '.join(bad[:4])}); refusing to resume")
            missing = set(self.model.trainable_state_dict()) - set(state["model"])
            if missing:
                raise ValueError(f"{path} does not fit the model: missing {sorted(missing)[:5]}")
            self.model.load_state_dict(state["model"], strict=False)
            try:
                behind = read_card(self.run_dir / CHECKPOINT)["step"] != state["step"]
            except FileNotFoundError:
                behind = True
            if behind and self.dist.rank == 0:
                print(f"{self.run_dir / CHECKPOINT} is behind {path} (killed between the two writes): rewriting it")
                save_critic(self.run_dir / CHECKPOINT, self.model, {**self._card(), "step": state["step"]})
        else:
            card = load_weights(self.model, self.run_dir / CHECKPOINT)
            if card["step"] != state["step"]:
                raise ValueError(f"{self.run_dir}: checkpoint step {card['step']} != trainer state step "
                                 f"{state['step']}")
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.ema = state["ema"]
        torch.set_rng_state(state["torch_rng"])
        self.step, self.history = state["step"], state["history"]
