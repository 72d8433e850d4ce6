"""``marl-vlcm train``: MAPPO on a TorchRL collector with the critic the config names.

One iteration = collect ``frames_per_batch`` frames, value them once (``critic.estimate_values``), GAE,
then ``epochs x minibatches`` PPO steps. Each iteration logs team return, episode length, success,
losses, explained variance, entropy, frames/s and the time split (collection / critic / training), and the
critic's explained variance and Spearman against the discounted returns the policy realised in the batch
(:mod:`marl_vlcm.algorithms.value_quality`).
"""

from __future__ import annotations

import contextlib
import json
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector
from torchrl.data import Categorical, OneHot
from tqdm import tqdm

from marl_vlcm.algorithms.actor import add_actor_inputs, make_actor
from marl_vlcm.algorithms.collectors import check_collector, check_collector_installed, collector_envs, make_collector
from marl_vlcm.algorithms.evaluation import SUCCESS, evaluate, record_video
from marl_vlcm.algorithms.mappo import Mappo
from marl_vlcm.algorithms.value_quality import value_quality
from marl_vlcm.checkpoint import (
    config_differences,
    default_values,
    load_checkpoint,
    non_finite_tensors,
    save_checkpoint,
    wrapped_layout_keys,
)
from marl_vlcm.critics import critic_names, make_critic
from marl_vlcm.critics.modes import legacy_critic_dict
from marl_vlcm.critics.registry import critic_env_kwargs
from marl_vlcm.envs.torchrl_env import BACKENDS, episode_limit, make_train_env, train_env_names, world_info
from marl_vlcm.io import atomic_path, remove_stale_temps
from marl_vlcm.jobs.train_config import TrainConfig, register_configs  # noqa: F401  (the CLI's hook)
from marl_vlcm.keys import ACTION, DONE, EPISODE_RETURN
from marl_vlcm.metrics_logger import MetricsLogger
from marl_vlcm.nn import autocast_dtype, check_device
from marl_vlcm.plots import plot_run
from marl_vlcm.precision import check_precision, resolve_precision
from marl_vlcm.run_dir import check_run_dir, clear_for_overwrite
from marl_vlcm.validation import check_interval, check_multiple, check_non_negative, check_positive, check_seed

CHECKPOINT = "checkpoint.pt"
# a stacked seed's checkpoint of the iteration before, kept while the seeds' new checkpoints are written
PREVIOUS = "checkpoint.prev.pt"
# Config fields a resumed run may change (a longer run, other logging or evaluation, another device or
# directory; ``precision`` only to one that runs in the checkpoint's, see ``check_resume``); every other
# field must equal the checkpoint's, or the resumed run is not the one it continues.
RESUME_MAY_CHANGE = ("total_frames", "run_dir", "resume", "overwrite", "logger", "eval", "checkpoint_every",
                     "keep_checkpoints", "threads", "device", "precision", "collector.threads", "defaults")


def check_resume(cfg: TrainConfig) -> None:
    """``resume=true`` needs a checkpoint in ``run_dir`` whose config matches ``cfg`` (but for
    :data:`RESUME_MAY_CHANGE`); otherwise a ``ValueError`` says what is missing or lists the differences."""
    path = Path(cfg.run_dir) / CHECKPOINT
    if not path.is_file():
        raise ValueError(f"resume=true but {path} does not exist: nothing to resume (drop resume=true to start "
                         "a new run)")
    state = load_checkpoint(path)
    trained_in, runs_in = state.get("precision", state["config"].get("precision")), resolve_precision(
        cfg.precision, cfg.device)
    if trained_in != runs_in:  # bf16 and fp32 runs part after one step: the resumed run would be neither
        raise ValueError(f"{path} was trained in {trained_in}, but precision={cfg.precision} runs in {runs_in} on "
                         f"device={cfg.device} here; resume with precision={trained_in}")
    saved, new = dict(state["config"]), asdict(cfg)
    for config in (saved, new):  # a deprecated critic word (the MLP's ``frozen``) is compared as today's
        if isinstance(config.get("critic"), dict):
            config["critic"] = legacy_critic_dict(config["critic"])
    differences = config_differences(saved, new, RESUME_MAY_CHANGE, default_values(cfg))
    if differences:
        raise ValueError(f"resume=true: the config differs from the one {path} was trained with in "
                         f"{len(differences)} field(s) that must match: " + "; ".join(differences)
                         + f" (fields that may change on resume: {', '.join(RESUME_MAY_CHANGE[:-1])})")


def validate(cfg: TrainConfig) -> None:
    """Fail before any work on a bad value, naming the key and what is valid."""
    if cfg.env.name not in train_env_names():
        raise ValueError(f"env={cfg.env.name!r} is invalid; valid envs: {', '.join(train_env_names())}")
    if cfg.env.backend not in BACKENDS:
        raise ValueError(f"env.backend={cfg.env.backend!r} is invalid: expected one of {list(BACKENDS)}")
    check_precision(cfg.precision)
    if cfg.critic.name not in critic_names():
        raise ValueError(f"critic={cfg.critic.name!r} is invalid; valid critics: {', '.join(critic_names())}")
    for key in ("total_frames", "frames_per_batch"):
        if getattr(cfg, key) <= 0:
            raise ValueError(f"{key}={getattr(cfg, key)} is invalid: expected a positive number of frames")
    for key, value in (("env.num_envs", cfg.env.num_envs), ("collector.workers", cfg.collector.workers),
                       ("algorithm.epochs", cfg.algorithm.epochs),
                       ("algorithm.minibatches", cfg.algorithm.minibatches)):
        if value <= 0:
            raise ValueError(f"{key}={value} is invalid: expected a positive integer")
    check_ranges(cfg)
    check_collector(cfg.collector)
    check_budgets(cfg)
    check_collector_installed(cfg.collector)
    check_device(cfg.device)
    check_critic = getattr(cfg.critic, "check", None)  # the critic's own values and checkpoint kind
    if callable(check_critic):
        check_critic()
    if cfg.resume:
        check_resume(cfg)


def check_budgets(cfg: TrainConfig) -> None:
    """Batches that split evenly over envs, minibatches and chunks, and budgets that nothing cuts or rounds."""
    envs = collector_envs(cfg.collector, cfg.env.num_envs)
    per = "collector.nodes" if cfg.collector.backend == "ray" else "collector.workers"
    check_multiple("frames_per_batch", cfg.frames_per_batch, f"env.num_envs * {per}", envs)
    check_multiple("frames_per_batch", cfg.frames_per_batch, "algorithm.minibatches", cfg.algorithm.minibatches)
    if cfg.actor.rnn and not cfg.actor.share_params:
        raise ValueError("actor.rnn=true needs actor.share_params=true: the GRU actor is one network for all agents")
    steps = cfg.frames_per_batch // envs
    if cfg.actor.rnn and (cfg.algorithm.chunk_length <= 0 or steps % cfg.algorithm.chunk_length):
        raise ValueError(f"algorithm.chunk_length={cfg.algorithm.chunk_length} is invalid with actor.rnn=true: it "
                         f"must divide the {steps} steps per env of a batch (frames_per_batch / env.num_envs)")
    if cfg.actor.rnn and envs * steps // cfg.algorithm.chunk_length < cfg.algorithm.minibatches:
        raise ValueError(f"algorithm.minibatches={cfg.algorithm.minibatches} is invalid with actor.rnn=true: a batch "
                         f"has only {envs * steps // cfg.algorithm.chunk_length} chunks of algorithm.chunk_length "
                         "steps")
    if cfg.total_frames < cfg.frames_per_batch:
        raise ValueError(f"total_frames={cfg.total_frames} is invalid: less than one batch "
                         f"(frames_per_batch={cfg.frames_per_batch})")
    check_multiple("total_frames", cfg.total_frames, "frames_per_batch", cfg.frames_per_batch)
    if cfg.eval.every_frames:  # evaluations fall on batch ends: another value would be moved to one
        check_multiple("eval.every_frames", cfg.eval.every_frames, "frames_per_batch", cfg.frames_per_batch)
    both = cfg.env.overrides.get("max_steps")
    if cfg.env.max_steps is not None and both is not None and both != cfg.env.max_steps:
        raise ValueError(f"env.max_steps={cfg.env.max_steps} and env.overrides.max_steps={both} disagree; valid: "
                         "set the episode limit once, as env.max_steps")


def check_ranges(cfg: TrainConfig) -> None:
    """Seeds, step limits, learning rates and the MAPPO coefficients in their valid ranges."""
    check_seed("seed", cfg.seed)
    check_positive("checkpoint_every", cfg.checkpoint_every, "int")
    if cfg.env.max_steps is not None:
        check_positive("env.max_steps", cfg.env.max_steps, "int")
    if cfg.threads is not None:
        check_positive("threads", cfg.threads, "int")
    check_positive("actor.lr", cfg.actor.lr, "learning rate")
    if hasattr(cfg.critic, "lr"):
        check_positive("critic.lr", cfg.critic.lr, "learning rate")
    algorithm = cfg.algorithm
    check_interval("algorithm.gamma", algorithm.gamma, 0.0, 1.0, low_open=True, high_open=False)
    check_interval("algorithm.lmbda", algorithm.lmbda, 0.0, 1.0, low_open=False, high_open=False)
    check_positive("algorithm.clip_epsilon", algorithm.clip_epsilon)
    check_positive("algorithm.max_grad_norm", algorithm.max_grad_norm)
    check_positive("algorithm.adam_eps", algorithm.adam_eps)
    check_non_negative("algorithm.entropy_coef", algorithm.entropy_coef)
    check_non_negative("algorithm.critic_coef", algorithm.critic_coef)
    check_non_negative("eval.episodes", cfg.eval.episodes)
    check_non_negative("eval.every_frames", cfg.eval.every_frames)


class _EnvFactory:
    """Builds one collection env with what ``actor`` reads (a picklable callable, for collector processes
    and Ray actors)."""

    def __init__(self, name: str, num_envs: int, kwargs: dict[str, Any], actor) -> None:
        # not ``self.kwargs``: TorchRL's collectors pass a factory's ``kwargs`` attribute to its call
        self.name, self.num_envs, self.env_kwargs, self.actor = name, num_envs, dict(kwargs), actor

    def __call__(self):
        return add_actor_inputs(make_train_env(self.name, self.num_envs, **self.env_kwargs), self.actor)


class Trainer:
    """Everything one run holds: env, actor, critic, learner, collector, logger."""

    def __init__(self, cfg: TrainConfig) -> None:
        validate(cfg)
        # the run directory (checked by the CLI before it writes config.yaml, and here for direct use; not in
        # validate, which also checks the arguments of runs a grid will resume or reuse)
        check_run_dir("train", cfg.run_dir, resume=cfg.resume, overwrite=cfg.overwrite)
        self.cfg, self.run_dir = cfg, Path(cfg.run_dir)
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if cfg.overwrite:  # nothing of the replaced run may pass for this one's
            clear_for_overwrite("train", self.run_dir)
        for directory in (self.run_dir, self.run_dir / "checkpoints"):  # temp files of a killed run
            remove_stale_temps(directory)
        torch.manual_seed(cfg.seed)
        if cfg.threads:
            torch.set_num_threads(cfg.threads)
        self.env_kwargs = {"team_reward": cfg.env.team_reward, "backend": cfg.env.backend,
                           **cfg.env.world_overrides()}
        # collection envs also emit what the critic reads (BEV frames for critic=vlcm); evaluation ones do not
        self.collect_kwargs = {**self.env_kwargs, **critic_env_kwargs(cfg.critic)}
        env = self._make_env()
        # what the networks run in here: auto is bf16 only where bf16 is native; bf16 warns where emulated
        self.precision = resolve_precision(cfg.precision, cfg.device)
        dtype = autocast_dtype(self.precision)
        self.actor = make_actor(cfg.actor, env)
        add_actor_inputs(env, self.actor)
        self.critic = make_critic(cfg.critic, world_info(env, cfg.env.name, cfg.env.world_overrides()))
        self.critic.check_algorithm(cfg.algorithm)
        self.learner = Mappo(cfg.algorithm, self.actor, self.critic, cfg.actor.lr, cfg.critic.lr, autocast=dtype,
                             device_type=torch.device(cfg.device).type).to(cfg.device)
        self.generator = torch.Generator().manual_seed(cfg.seed)
        self.n_iters = cfg.total_frames // cfg.frames_per_batch
        self.iteration, self.history = 0, []
        if cfg.resume:
            self._load(load_checkpoint(self.run_dir / CHECKPOINT))
        self.collector = self._make_collector(env)
        self._batches = None if isinstance(self.collector, Collector) else iter(self.collector)
        self.logger = MetricsLogger(self.run_dir, cfg.logger, OmegaConf.to_container(OmegaConf.structured(cfg)),
                                    resume_step=self.iteration * cfg.frames_per_batch if self.iteration else None,
                                    job="train",
                                    name=f"{cfg.env.name}-{cfg.critic.name}-seed{cfg.seed}".replace("/", "-"),
                                    group=f"{cfg.env.name}-{cfg.critic.name}".replace("/", "-"),
                                    tags=["train", cfg.env.name, cfg.critic.name, f"seed{cfg.seed}"])

    def _make_env(self):
        return make_train_env(self.cfg.env.name, self.cfg.env.num_envs, seed=self.cfg.seed, **self.collect_kwargs)

    def _make_collector(self, env):
        cfg = self.cfg
        make = _EnvFactory(cfg.env.name, cfg.env.num_envs, self.collect_kwargs, self.actor)
        return make_collector(cfg.collector, make, self.actor, cfg.frames_per_batch, device=cfg.device,
                              seed=cfg.seed + 7919 * self.iteration, env=env)

    def _collect(self):
        with torch_threads(self.cfg.collector.threads):
            if isinstance(self.collector, Collector):
                # Seed each batch from (seed, iteration): a resumed run replays exactly the same data.
                self.collector.set_seed(self.cfg.seed * 1_000_003 + self.iteration)
                return self.collector.rollout().clone()
            return next(self._batches)

    def train(self) -> dict[str, Any]:
        """Run the remaining iterations; returns the summary also written to ``summary.json``."""
        cfg = self.cfg
        bar = tqdm(total=self.n_iters * cfg.frames_per_batch, initial=self.iteration * cfg.frames_per_batch,
                   unit="frame", unit_scale=True, desc=f"train {cfg.env.name} critic={cfg.critic.name}")
        while self.iteration < self.n_iters:
            metrics = self._iteration()
            self._keep(metrics)
            bar.update(cfg.frames_per_batch)
            bar.set_postfix(fps=f"{metrics['time/fps']:.0f}", ret=f"{metrics.get('train/team_return', np.nan):.2f}")
        bar.close()
        self.collector.shutdown()
        return self._finish()

    def _keep(self, metrics: dict[str, float]) -> None:
        """An iteration's metrics into the history and the logs, and a checkpoint when one is due."""
        self.history.append(metrics)
        self.logger.log(metrics, step=metrics["frames"])
        if self._checkpoint_due(self.iteration):
            self._save()

    def _checkpoint_due(self, iteration: int) -> bool:
        """Whether the run saves its checkpoint once it has finished ``iteration``."""
        return iteration % self.cfg.checkpoint_every == 0 or iteration == self.n_iters

    def _iteration(self) -> dict[str, float]:
        start = time.perf_counter()
        batch = self._collect().to(self.cfg.device)
        collected = time.perf_counter()
        quality = self._value(batch)
        valued = time.perf_counter()
        losses = self.learner.update(batch, self.generator)
        self._check_finite(losses)
        if not isinstance(self.collector, Collector):
            self.collector.update_policy_weights_()
        return self._record(batch, losses, quality, start, collected, valued, time.perf_counter())

    def _value(self, batch) -> dict[str, float]:
        """GAE's values and advantages of a batch, in place, and the critic's values against the returns this
        policy realised (episodes ending in the batch)."""
        self.learner.advantages(batch)
        valued = time.perf_counter()
        quality = value_quality(batch, self.cfg.algorithm.gamma) if batch.batch_dims == 2 else {}
        quality["time/value_quality_s"] = time.perf_counter() - valued
        return quality

    def _record(self, batch, losses: dict[str, float], quality: dict[str, float], start: float, collected: float,
                valued: float, trained: float) -> dict[str, float]:
        """One iteration done: its metrics (and an evaluation when one is due), from its batch, losses, value
        quality and the times its collection, valuation and update ended."""
        cfg = self.cfg
        self.iteration += 1
        frames = self.iteration * cfg.frames_per_batch
        metrics = {"iteration": self.iteration, "frames": frames, **episode_metrics(batch),
                   **{f"train/{k}": v for k, v in losses.items()}, **quality,
                   "time/collection_s": collected - start, "time/critic_s": valued - collected,
                   "time/training_s": trained - valued, "time/fps": cfg.frames_per_batch / (trained - start)}
        if cfg.eval.episodes and (cfg.eval.every_frames and frames % cfg.eval.every_frames < cfg.frames_per_batch
                                  or self.iteration == self.n_iters):
            metrics.update(self._evaluate(video=self.iteration == self.n_iters))
        metrics["time/iteration_s"] = time.perf_counter() - start
        return metrics

    def _check_finite(self, losses: dict[str, float]) -> None:
        """Stop (before anything of this iteration is saved) when a loss or a learner tensor is not finite:
        the checkpoint on disk stays the last good one."""
        iteration = self.iteration + 1
        saved = Path(self.run_dir) / CHECKPOINT
        last = f"the last good checkpoint is {saved}" if saved.exists() else "no checkpoint was written"
        # losses and entropy only: explained variance is NaN by definition on constant targets
        bad_losses = {k: v for k, v in losses.items()
                      if (k.startswith("loss") or k == "entropy") and not np.isfinite(v)}
        bad = non_finite_tensors(self.learner.state_dict())
        if bad_losses or bad:
            what = ", ".join([f"loss {k}={v}" for k, v in bad_losses.items()]
                             + ([f"{len(bad)} non-finite learner tensor(s) ({', '.join(bad[:4])})"] if bad else []))
            raise FloatingPointError(f"non-finite values at iteration {iteration}: {what}; stopped ({last}). "
                                     "Lower actor.lr / critic.lr or check the rewards")

    def _evaluate(self, video: bool) -> dict[str, float]:
        cfg, start = self.cfg, time.perf_counter()
        steps = episode_limit(cfg.env.name, cfg.env.world_overrides())
        metrics = evaluate(self.actor, cfg.env.name, cfg.eval.episodes, seed=10_000 + cfg.seed, steps=steps,
                           **self.env_kwargs)
        if cfg.eval.sampled:
            sampled = evaluate(self.actor, cfg.env.name, cfg.eval.episodes, seed=10_000 + cfg.seed, steps=steps,
                               deterministic=False, **self.env_kwargs)
            metrics.update({k.replace("eval/", "eval_sampled/", 1): v for k, v in sampled.items()})
        if video and cfg.eval.video:
            record_video(self.actor, cfg.env.name, self.run_dir / "eval.gif", seed=10_000 + cfg.seed,
                         **cfg.env.world_overrides())
        return {**metrics, "time/eval_s": time.perf_counter() - start}

    def _state(self) -> dict[str, Any]:
        return {"iteration": self.iteration, "history": self.history, "learner": self.learner.state_dict(),
                "optimizer": self.learner.optimizer.state_dict(), "torch_rng": torch.get_rng_state(),
                "generator": self.generator.get_state(), "config": asdict(self.cfg), "precision": self.precision}

    def _save(self) -> None:
        state = self._state()
        save_checkpoint(self.run_dir / CHECKPOINT, state)
        if self.cfg.keep_checkpoints:  # policies at several stages of training, e.g. dataset levels
            frames = self.iteration * self.cfg.frames_per_batch
            save_checkpoint(self.run_dir / "checkpoints" / f"frames_{frames:010d}.pt", state)

    def _load(self, state: dict[str, Any]) -> None:
        bad = non_finite_tensors(state["learner"])
        if bad:
            raise ValueError(f"{self.run_dir / CHECKPOINT} holds non-finite tensors ({', '.join(bad[:4])}); "
                             "refusing to resume from it")
        self.learner.load_state_dict(wrapped_layout_keys(state["learner"], self.learner.state_dict()))
        self.learner.optimizer.load_state_dict(state["optimizer"])
        torch.set_rng_state(state["torch_rng"])
        self.generator.set_state(state["generator"])
        self.iteration, self.history = state["iteration"], state["history"]

    def _finish(self) -> dict[str, Any]:
        cfg, history = self.cfg, self.history
        frames = history[-1]["frames"]
        busy = sum(h["time/collection_s"] + h["time/critic_s"] + h["time/training_s"] for h in history)
        wall = sum(h["time/iteration_s"] for h in history)
        summary = {"label": f"{cfg.env.name} critic={cfg.critic.name}", "env": cfg.env.name,
                   "critic": cfg.critic.name, "seed": cfg.seed, "frames": frames, "iterations": len(history),
                   "frames_per_batch": cfg.frames_per_batch, "wall_s": wall,
                   "train_fps": frames / busy, "fps": frames / wall,
                   # null where nothing was measured (no episode ended, eval.episodes=0): NaN is not JSON
                   "final_team_return": finite_or_none(history[-1].get("train/team_return")),
                   "final_eval_return": finite_or_none(history[-1].get("eval/team_return")),
                   # a point leaves out what is undefined in its iteration (explained variance of constant
                   # targets), as it leaves out what was not measured
                   "curve": [{k: v for k, v in h.items() if (not k.startswith("time/") or k == "time/fps")
                              and finite_or_none(v) is not None} for h in history]}
        with atomic_path(self.run_dir / "summary.json") as tmp:
            tmp.write_text(json.dumps(summary, indent=1, allow_nan=False))
        plot_run(history, self.run_dir / "curve.png", summary["label"])
        self.logger.log_artifact(self.run_dir / "eval.gif", "video")
        self.logger.log_artifact(self.run_dir / CHECKPOINT, "model")
        self.logger.close()
        return summary


class StackedTrainer:
    """Runs of one config but their seeds, trained in one process, each as it would be alone.

    Each seed has its :class:`Trainer`, built as alone (its modules initialised from its seed), which holds
    what is per run: its history, logs, evaluation, checkpoints and summary. What costs per call is done for
    all at once: one env holds every run's copies (a block per run, each seeded as the run's own env,
    :mod:`marl_vlcm.envs.seeding`), the actors act together (:class:`StackedActor`) and the updates are one
    (:class:`StackedMappo`). Random numbers are drawn on each run's own stream (:class:`SeedStreams`).
    """

    def __init__(self, cfgs: list[TrainConfig]) -> None:
        if obstacle := stacking_obstacle(cfgs):
            raise ValueError(f"seeds={[c.seed for c in cfgs]} cannot be trained in one process: {obstacle}")
        check_stacked(cfgs)
        if cfgs[0].resume:
            align_checkpoints([Path(cfg.run_dir) for cfg in cfgs])
        self.trainers: list[Trainer] = []  # the seeds still training
        self.streams: dict[int, torch.Tensor] = {}  # seed -> its random stream, while it is not stacked
        self.failed: dict[int, str] = {}  # seed -> why it stopped
        for cfg in cfgs:
            trainer = Trainer(cfg)
            self.streams[cfg.seed] = torch.get_rng_state()  # where the run alone begins its next rollout
            trainer.collector.shutdown()
            self.trainers.append(trainer)
        self.stacked: list[Trainer] = []  # the seeds of the stacked learner, actor and env below
        self.collector = None
        lowest = min(t.iteration for t in self.trainers)
        self._stack([t for t in self.trainers if t.iteration == lowest])

    def _stack(self, trainers: list[Trainer]) -> None:
        """Stack ``trainers``' learners (from their modules and optimizer states), actors (on their random
        streams) and envs; the seeds stacked before keep their streams."""
        from marl_vlcm.algorithms.seeds import SeedStreams, StackedActor, StackedMappo

        self._unstack()
        first = trainers[0]
        self.learner = StackedMappo([t.learner for t in trainers])
        self.learner.load_optimizer_states([t.learner.optimizer.state_dict() for t in trainers])
        cfg = first.cfg
        self.n_envs = cfg.env.num_envs
        env = make_train_env(cfg.env.name, len(trainers) * self.n_envs, seed=[t.cfg.seed for t in trainers],
                             **first.collect_kwargs)
        streams = SeedStreams([self.streams.pop(t.cfg.seed) for t in trainers])
        self.actor = StackedActor([t.actor for t in trainers], SeedStreams(streams.states),
                                  params=self.learner.actor_parameters())
        add_actor_inputs(env, first.actor)
        self.collector = make_collector(cfg.collector, lambda: env, self.actor, len(trainers) * cfg.frames_per_batch,
                                        device=cfg.device, env=env)
        self.actor.streams = streams  # what building the collector drew was no run's
        self.stacked = list(trainers)

    def _unstack(self) -> None:
        """Keep the stacked seeds' random streams and shut their env down."""
        for k, trainer in enumerate(self.stacked):
            self.streams[trainer.cfg.seed] = self.actor.streams.states[k]
        if self.collector is not None:
            self.collector.shutdown()
        self.stacked, self.collector = [], None

    def train(self) -> list[dict[str, Any]]:
        """Run every seed's remaining iterations; returns the summaries of the seeds that finished. Seeds that
        resume from different iterations (a process killed while it wrote their checkpoints) are trained
        together from the furthest behind: those at its iteration until they reach the next seeds', and so on."""
        first = self.trainers[0]
        total = first.n_iters * first.cfg.frames_per_batch * len(self.trainers)
        done = sum(t.iteration for t in self.trainers) * first.cfg.frames_per_batch
        bar = tqdm(total=total, initial=done, unit="frame", unit_scale=True,
                   desc=f"train {first.cfg.env.name} critic={first.cfg.critic.name} x{len(self.trainers)} seeds")
        while behind := [t for t in self.trainers if t.iteration < t.n_iters]:
            lowest = min(t.iteration for t in behind)
            group = [t for t in behind if t.iteration == lowest]
            if group != self.stacked:
                self._stack(group)
            runs = self._iteration()
            bar.update(first.cfg.frames_per_batch * len(runs))
            if runs:
                bar.set_postfix(fps=f"{len(runs) * runs[0]['time/fps']:.0f}")
        bar.close()
        self._unstack()
        return [trainer._finish() for trainer in self.trainers]

    def _iteration(self) -> list[dict[str, float]]:
        start, trainers, n = time.perf_counter(), self.stacked, self.n_envs
        iteration = trainers[0].iteration
        with torch_threads(trainers[0].cfg.collector.threads):
            # each block from (its seed, the iteration), as each run alone seeds its batch
            self.collector.set_seed([t.cfg.seed * 1_000_003 + iteration for t in trainers], static_seed=True)
            batch = self.collector.rollout().clone()
        batches = [batch[k * n:(k + 1) * n] for k in range(len(trainers))]
        collected = time.perf_counter()
        qualities = [trainer._value(b) for trainer, b in zip(trainers, batches)]
        valued = time.perf_counter()
        losses = self.learner.update(batches, [t.generator for t in trainers])
        stopped = []
        for k, (trainer, run_losses) in enumerate(zip(trainers, losses)):
            try:
                trainer._check_finite(run_losses)
            except FloatingPointError as error:  # this seed stops, as its run alone would; the others go on
                self.failed[trainer.cfg.seed] = str(error)
                print(f"seed {trainer.cfg.seed} stopped: {error}", flush=True)
                stopped.append(k)
        self.learner.sync()
        trained = time.perf_counter()
        out = []
        # the seeds' checkpoints are written one after another: until all are, each keeps its last one, so that
        # a process killed among them resumes every seed from one iteration (align_checkpoints)
        saving = [t for t in trainers if t._checkpoint_due(t.iteration + 1)]
        for trainer in saving:
            keep_previous(trainer.run_dir)
        for k, trainer in enumerate(trainers):
            if k in stopped:
                continue
            with self.actor.streams.run(k):
                metrics = trainer._record(batches[k], losses[k], qualities[k], start, collected, valued, trained)
                self.learner.write_optimizer_state(k, trainer.learner.optimizer)
                trainer._keep(metrics)
            out.append(metrics)
        for trainer in saving:
            (trainer.run_dir / PREVIOUS).unlink(missing_ok=True)
        if stopped:  # restacked without them at the next iteration
            self._unstack()
            self.trainers = [t for t in self.trainers if t.cfg.seed not in self.failed]
        return out


def keep_previous(run_dir: Path) -> None:
    """``run_dir``'s checkpoint also as :data:`PREVIOUS` (a hard link: the checkpoint's next atomic write
    replaces the name, not the file; a copy where the filesystem has no hard links)."""
    import shutil

    (run_dir / PREVIOUS).unlink(missing_ok=True)
    if (run_dir / CHECKPOINT).exists():
        try:
            os.link(run_dir / CHECKPOINT, run_dir / PREVIOUS)
        except OSError:
            with atomic_path(run_dir / PREVIOUS) as tmp:
                shutil.copyfile(run_dir / CHECKPOINT, tmp)


def align_checkpoints(run_dirs: list[Path]) -> None:
    """Seeds trained together and killed while their checkpoints were written one after another: each seed
    already at the later iteration goes back to its :data:`PREVIOUS` one, so that all resume from one iteration
    (as they would have gone on together). Where a seed has no such checkpoint, the seeds resume from their
    own iterations (:meth:`StackedTrainer.train`)."""
    at = {d: load_checkpoint(d / CHECKPOINT)["iteration"] for d in run_dirs if (d / CHECKPOINT).exists()}
    lowest = min(at.values(), default=0)
    for run_dir, iteration in at.items():
        previous = run_dir / PREVIOUS
        if iteration > lowest and previous.exists() and load_checkpoint(previous)["iteration"] == lowest:
            os.replace(previous, run_dir / CHECKPOINT)
    for run_dir in run_dirs:
        (run_dir / PREVIOUS).unlink(missing_ok=True)


def finite_or_none(value: float | None) -> float | None:
    """``value``, or ``None`` where it is missing or not finite (for strict JSON)."""
    return value if value is not None and np.isfinite(value) else None


@contextlib.contextmanager
def torch_threads(threads: int | None):
    """Run the block with ``threads`` torch intra-op threads (``None``: leave them as they are)."""
    previous = torch.get_num_threads()
    if threads:
        torch.set_num_threads(threads)
    try:
        yield
    finally:
        torch.set_num_threads(previous)


def episode_metrics(batch) -> dict[str, float]:
    """Team return, length and success of the episodes that ended in ``batch``."""
    done = batch["next", DONE].squeeze(-1)
    if not done.any():
        return {}
    metrics = {"train/team_return": float(batch["next", *EPISODE_RETURN].mean(-2).squeeze(-1)[done].mean()),
               "train/episodes": float(done.sum())}
    if "step_count" in batch["next"].keys():
        metrics["train/episode_length"] = float(batch["next", "step_count"].squeeze(-1)[done].float().mean())
    if SUCCESS in batch["next"].keys():
        metrics["train/success"] = float(batch["next", SUCCESS].squeeze(-1)[done].float().mean())
    return metrics


def expand(cfg):
    """The runs a train config asks for, as config nodes: with ``seeds``, one per seed (its ``seed`` set, so
    that its ``run_dir`` resolves with it, and no seed list); else the config itself. Refuses an empty seed
    list, one that repeats a seed, or one folder for several seeds, before any work."""
    from omegaconf import OmegaConf

    if cfg.seeds is None:
        return [cfg]
    seeds = list(cfg.seeds)
    if not seeds:
        raise ValueError("seeds=[] is invalid; valid: one or more distinct seeds, or no seeds= (the one run of seed)")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds={seeds} repeats a seed; valid: distinct seeds")
    runs = []
    for seed in seeds:
        node = cfg.copy()
        node.seed, node.seeds = seed, None
        runs.append(node)
    dirs = [OmegaConf.to_container(node, resolve=True)["run_dir"] for node in runs]
    if len(set(dirs)) != len(dirs):
        raise ValueError(f"seeds={seeds}: run_dir={cfg.run_dir!r} names one folder for several seeds; valid: a "
                         "run_dir with ${seed} in it (the default has)")
    return runs


def _world_facts(cfg: TrainConfig) -> tuple[bool, int]:
    """Whether ``cfg``'s world acts continuously, and the bytes of one frame's tensors (root and next)."""
    env = make_train_env(cfg.env.name, 1, **cfg.env.world_overrides())
    continuous = not isinstance(env.full_action_spec[ACTION], (Categorical, OneHot))
    frame = env.fake_tensordict().bytes()
    env.close()
    return continuous, frame


def stacking_obstacle(cfgs: list[TrainConfig]) -> str | None:
    """Why one process cannot train these runs together (:class:`StackedTrainer`), naming the setting; ``None``
    when it can. The CLI then trains one process per seed instead (:func:`marl_vlcm.cli.main`)."""
    cfg = cfgs[0]
    if cfg.collector.backend != "local" or cfg.collector.workers != 1:
        return ("seeds trained together collect in their process: collector.backend=local and collector.workers=1 "
                f"(got {cfg.collector.backend}, {cfg.collector.workers})")
    if cfg.actor.rnn:
        return "seeds trained together stack feed-forward actors (got actor.rnn=true)"
    if cfg.env.backend != "batched" or cfg.env.name.startswith("vmas/"):
        return (f"seeds trained together are blocks of one batched marl-vlcm world; env={cfg.env.name} with "
                f"env.backend={cfg.env.backend} takes one seed")
    if cfg.critic.name not in STACKED_CRITICS:
        return f"critic={cfg.critic.name} does not stack (critics that do: {', '.join(STACKED_CRITICS)})"
    continuous, _ = _world_facts(cfg)
    if continuous and cfg.algorithm.entropy_coef > 0:
        return (f"algorithm.entropy_coef={cfg.algorithm.entropy_coef} with continuous actions (env={cfg.env.name}): "
                "TorchRL then estimates the entropy by sampling inside the loss, which seeds trained together "
                "cannot draw each on its own stream")
    return None


def check_stacked(cfgs: list[TrainConfig]) -> None:
    """Refuse, before any work, seeds whose batches one process cannot hold (runs that stack at all:
    :func:`stacking_obstacle`)."""
    cfg = cfgs[0]
    _, frame = _world_facts(cfg)
    need, free = frame * cfg.frames_per_batch * BATCH_COPIES * len(cfgs), available_memory()
    if need > MEMORY_SHARE * free:
        raise ValueError(f"seeds=[...] with {len(cfgs)} seeds of frames_per_batch={cfg.frames_per_batch} "
                         f"(env.num_envs={cfg.env.num_envs}) needs about {need / 2**30:.1f} GiB for its batches, more "
                         f"than {MEMORY_SHARE:.0%} of the {free / 2**30:.1f} GiB available; valid: fewer seeds per "
                         "process or a smaller frames_per_batch")


MEMORY_SHARE = 0.8  # of the available memory, at most, for the batches of seeds trained together
# a seed's batch is held about this many times over (rollout, its clone, the training view, minibatches): its
# memory is this times frames_per_batch times a frame's tensors (from the env's specs)
BATCH_COPIES = 6


def available_memory() -> int:
    """Bytes of memory available to a new process (``MemAvailable`` of /proc/meminfo; where it is missing,
    the physical memory)."""
    with contextlib.suppress(OSError):  # no /proc (not Linux): the physical memory below
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemAvailable:"):
                return int(line.split()[1]) * 1024
    return os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES")


# critics whose learners stack (they value states one by one): every MLP critic, pretrained or not, in any mode
STACKED_CRITICS = ("mlp",)


def run(cfg: TrainConfig) -> dict[str, Any]:
    """Train (or resume) one run; returns its summary."""
    return Trainer(cfg).train()


def run_together(cfgs: list[TrainConfig]) -> dict[int, str]:
    """Train (or resume) the runs of several seeds in one process; returns the seeds that stopped on
    non-finite values, each with its error (the others finished)."""
    trainer = StackedTrainer(cfgs)
    trainer.train()
    return trainer.failed
