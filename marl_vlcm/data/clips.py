"""Streaming clips of the MA-VLCM dataset, with their TD and Monte-Carlo targets.

A clip is ``H`` consecutive steps of one episode. Two conventions say which return a clip predicts:

* ``forward`` (the paper's): steps ``t .. t+H-1`` predict the return from ``t``; steps past the episode
  end are padding.
* ``causal``: steps ``t-H+1 .. t`` predict the return from ``t``. Near the episode start (``t < H-1``) the
  clip is steps ``0 .. H-1`` and the value is read at position ``t``: the model is causal, so that position
  sees steps ``0 .. t`` only, exactly as MAPPO's critic sees an episode's first steps. A critic inside
  MAPPO values the state at ``t`` while the episode is running, when the future frames do not exist
  yet, so it must only see the past: the MAPPO critic is trained causal.

Each clip's ``value_index`` is the position whose output is the clip's value (``forward``: the last valid
step; ``causal``: the anchor ``t``).

Targets (team reward ``r_t`` = mean per-agent reward; ``T`` steps; beyond ``T`` rewards are zero):

* ``return_h``: ``G_t^(H) = sum_{k<H} gamma^k r_{t+k}``;
* ``terminal``: ``rho_{t+H}``, 1 when the recorded episode is over by step ``t+H`` (terminated, or
  truncated at the end of the data: the dataset's values are those of the recorded episodes, so the
  Monte-Carlo return and the bootstrap stop there alike);
* ``bootstrap``: the clip ``tau_{t+H}`` an EMA target network values for ``V = G_t^(H) + gamma^H (1 -
  rho_{t+H}) Vbar(tau_{t+H})``: ``forward``, steps ``t+H .. t+H+B-1`` with ``B = bootstrap_horizon <=
  64``; ``causal``, the window ``t+1 .. t+H`` that ends at ``t+H``;
* ``mc_return``: the full discounted return from ``t``; ``step_mc_return``: the same for every step
  of the clip (0 on padding), for critics that value every step of a clip at once.

Each clip carries its world's observation ``layout`` (:class:`marl_vlcm.envs.info.ObservationLayout`,
from the episode's world and config), which the MA-VLCM's graph module reads the observations with.
Each step also carries ``times`` (its index in the episode, -1 on padding) and ``time_left`` (steps
before the world's time limit ``max_steps``, 0 on padding): a return-to-go of a time-limited episode
depends on it, and nothing in the frames or observations shows it.
"""

from __future__ import annotations

import functools
import json
import logging
import random
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from tensordict import NonTensorStack, TensorDict

from marl_vlcm.data.counterfactual import (
    constraint_family,
    discounted_returns_under,
    has_reward_terms,
    prompt_under,
    recorded_constraint,
)
from marl_vlcm.data.episodes import (
    DataError,
    Episode,
    ShardCheck,
    decode_episode,
    decode_png,
    read_samples,
    verify_shard,
)
from marl_vlcm.data.layout import split_datasets
from marl_vlcm.envs.info import ObservationLayout, world_family
from marl_vlcm.envs.registry import observation_layout

CONVENTIONS = ("forward", "causal")
ON_ERROR = ("raise", "skip")
ACTIONS = ("current", "previous")
MAX_BOOTSTRAP = 64
log = logging.getLogger(__name__)


class FrameError(ValueError):
    """A stored frame that does not decode (the loader adds the shard and sample)."""


@dataclass
class ClipConfig:
    """How clips are cut and what they carry.

    Attributes:
        horizon: ``H``, steps per clip.
        convention: ``forward`` or ``causal`` (see the module docstring).
        gamma: discount of the targets.
        bootstrap_horizon: steps of a ``forward`` bootstrap clip (``None``: ``horizon``; at most 64).
        clips_per_episode: random anchors drawn per episode and epoch (without replacement);
            ``0`` takes every ``stride``-th anchor instead, deterministically.
        stride: anchor spacing when ``clips_per_episode=0``.
        family_weights: multiply ``clips_per_episode`` for the episodes of a world family (``{rware: 2}``:
            twice the clips from each RWARE episode), to give a harder world more of the training stream.
        resolution: frames are resized to this many pixels in torch (``None``: as stored).
        frames: decode frames (off for critics or probes that read states only).
        bootstrap: cut the bootstrap clips.
        actions: ``current`` (step ``t`` carries ``a_t``, the paper's) or ``previous`` (``a_{t-1}``, zero at
            the episode start): a state value ``V(s_t)`` used as MAPPO's baseline must not see the action
            it is the baseline of, so the MAPPO critic is trained on ``previous``.
        constant_prompt: give every clip this prompt instead of its episode's (``None``: the episode's): the
            ablation with the language removed, since one constant text carries nothing about the task.
        relabel: give each clip of an episode that stores its reward terms a constraint drawn from its
            world's family (:mod:`marl_vlcm.data.counterfactual`), with that constraint's prompt and exact
            returns (hindsight relabelling: the same trajectory under every prompt of its family); a clip
            relabelled to another constraint than the episode's has no optimality level (``-1``).
        relabel_exclude: constraints never drawn (a held-out one).
        shuffle_buffer: clips held for shuffling (``0``: stream order).
        seed: seeds shard order, anchors and shuffling (with the epoch).
        on_error: ``raise`` on bad data, or ``skip`` it (logged and counted in :attr:`ClipDataset.skipped`):
            the bad samples when the manifest's per-sample digests locate them, a sample whose frame does
            not decode, else the rest of the bad shard.
    """

    horizon: int = 32
    convention: str = "forward"
    gamma: float = 0.99
    bootstrap_horizon: int | None = None
    clips_per_episode: int = 8
    stride: int = 32
    family_weights: dict[str, float] = field(default_factory=dict)
    resolution: int | None = None
    frames: bool = True
    bootstrap: bool = True
    actions: str = "current"
    constant_prompt: str | None = None
    relabel: bool = False
    relabel_exclude: list[str] = field(default_factory=list)
    shuffle_buffer: int = 256
    seed: int = 0
    on_error: str = "raise"

    def __post_init__(self) -> None:
        if self.convention not in CONVENTIONS:
            raise ValueError(f"convention={self.convention!r} is invalid; valid: {', '.join(CONVENTIONS)}")
        if self.actions not in ACTIONS:
            raise ValueError(f"actions={self.actions!r} is invalid; valid: {', '.join(ACTIONS)}")
        if self.on_error not in ON_ERROR:
            raise ValueError(f"on_error={self.on_error!r} is invalid; valid: {', '.join(ON_ERROR)}")
        for name in ("horizon", "stride"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name}={getattr(self, name)!r} is invalid: expected an int >= 1")
        if self.bootstrap_horizon is not None and not 1 <= self.bootstrap_horizon <= MAX_BOOTSTRAP:
            raise ValueError(f"bootstrap_horizon={self.bootstrap_horizon!r} is invalid: expected 1..{MAX_BOOTSTRAP}")
        bad = {k: v for k, v in self.family_weights.items() if not v > 0}
        if bad:
            raise ValueError(f"family_weights={bad} is invalid: weights must be > 0")
        if self.clips_per_episode < 0 or self.shuffle_buffer < 0:
            raise ValueError("clips_per_episode and shuffle_buffer must be >= 0")
        if not 0.0 < self.gamma <= 1.0:
            raise ValueError(f"gamma={self.gamma!r} is invalid: expected a float in (0, 1]")

    @property
    def bootstrap_steps(self) -> int:
        return self.horizon if self.convention == "causal" or self.bootstrap_horizon is None \
            else self.bootstrap_horizon


def discounted_returns(rewards: np.ndarray, gamma: float) -> np.ndarray:
    """``(T + 1,)`` float64: ``out[t] = sum_{k >= 0} gamma^k r_{t+k}``, with ``out[T] = 0``."""
    out = np.zeros(len(rewards) + 1)
    for t in range(len(rewards) - 1, -1, -1):
        out[t] = rewards[t] + gamma * out[t + 1]
    return out


def dataset_dirs(sources: list[str]) -> list[str]:
    """Dataset directories: each source is one (it has a ``manifest.json``) or a split directory whose
    sub-directories are (``marl-vlcm collect split=...``). A split is taken whole or not at all: a world
    unfinished, missing or not of the split raises :class:`DataError` naming it
    (:func:`marl_vlcm.data.layout.split_datasets`), so that no job reads part of a split as if it were all."""
    dirs = []
    for source in sources:
        path = Path(source)
        if (path / "manifest.json").is_file():
            dirs.append(str(path))
            continue
        found = [str(p) for p in split_datasets(path)]
        if not found:
            raise FileNotFoundError(f"{source}: no manifest.json in it or its sub-directories (collect data first)")
        dirs += found
    return dirs


def shard_urls(sources: Sequence[str],
               entries: dict[str, dict[str, Any]] | None = None) -> list[tuple[str, int | None]]:
    """``(url, expected samples or None)`` for each shard of ``sources``: dataset directories (their
    ``manifest.json`` lists the shards and counts), shard paths or URLs. ``entries`` (if given) receives
    each listed shard's manifest entry (checksums), by url."""
    urls: list[tuple[str, int | None]] = []
    for source in sources:
        manifest = Path(source) / "manifest.json"
        if manifest.is_file():
            listed = json.loads(manifest.read_text())["shards"]
            urls += [(str(Path(source) / shard["name"]), shard["samples"]) for shard in listed]
            if entries is not None:
                entries.update({str(Path(source) / shard["name"]): shard for shard in listed})
        elif Path(source).is_dir():
            raise DataError(f"dataset directory {source} has no manifest.json (collection unfinished?)")
        else:
            urls.append((str(source), None))
    if not urls:
        raise ValueError("no shards: sources is empty")
    return urls


def split_shards(urls: Sequence[Any], rank: int, world_size: int, worker: int, workers: int) -> list[Any]:
    """The shards of one DDP rank's dataloader worker: rank-major round robin, so every shard goes to
    exactly one (rank, worker) pair."""
    return list(urls[rank::world_size][worker::workers])


class ClipDataset(torch.utils.data.IterableDataset):
    """Clips (dicts of tensors, see :func:`collate_clips`) streamed from WebDataset shards.

    Shards are shuffled per epoch, split by DDP rank (``torch.distributed`` when initialised, else
    ``rank``/``world_size``) and by dataloader worker. Call :meth:`set_epoch` between epochs.
    """

    def __init__(self, sources: Sequence[str] | str, config: ClipConfig | None = None, *,
                 rank: int | None = None, world_size: int | None = None) -> None:
        super().__init__()
        self.config = config or ClipConfig()
        self.entries: dict[str, dict[str, Any]] = {}  # url -> manifest entry (sha256, per-sample digests)
        self.urls = shard_urls([sources] if isinstance(sources, str) else list(sources), self.entries)
        self._checks: dict[str, ShardCheck] = {}
        if rank is None and torch.distributed.is_available() and torch.distributed.is_initialized():
            rank, world_size = torch.distributed.get_rank(), torch.distributed.get_world_size()
        self.rank, self.world_size = rank or 0, world_size or 1
        self.epoch = 0
        self.skipped: dict[str, int] = {}  # shard -> samples skipped (``on_error=skip``), in this process
        # the total over this process and its dataloader workers (shared memory, in the default start
        # method's context: the one DataLoader workers are started with)
        self._skipped_total = torch.multiprocessing.Value("l", 0)
        self._decoded_total = torch.multiprocessing.Value("l", 0)  # episodes decoded, the data-loading work

    @property
    def skipped_total(self) -> int:
        """Samples skipped on bad shards so far, by this process and its dataloader workers."""
        return int(self._skipped_total.value)

    @property
    def decoded_total(self) -> int:
        """Episodes decoded so far, by this process and its dataloader workers."""
        return int(self._decoded_total.value)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def my_shards(self) -> list[tuple[str, int | None]]:
        info = torch.utils.data.get_worker_info()
        worker, workers = (info.id, info.num_workers) if info else (0, 1)
        urls = list(self.urls)
        random.Random(f"{self.config.seed}/{self.epoch}").shuffle(urls)
        return split_shards(urls, self.rank, self.world_size, worker, workers)

    def _fault(self, url: str, exc: DataError, lost: int) -> None:
        """``on_error=raise``: raise ``exc``; ``skip``: count ``lost`` samples of ``url`` and log ``exc``."""
        if self.config.on_error == "raise":
            raise exc
        if lost:
            self.skipped[url] = self.skipped.get(url, 0) + lost
            with self._skipped_total.get_lock():
                self._skipped_total.value += lost
        log.warning("skipping %d sample(s) of %s: %s", lost, url, exc)

    def _check(self, url: str) -> ShardCheck | None:
        """The shard's verification against its manifest entry (once per process), ``None`` if unlisted."""
        entry = self.entries.get(url)
        if entry is None or "sha256" not in entry:
            return None
        if url not in self._checks:
            self._checks[url] = verify_shard(url, entry)
        return self._checks[url]

    def episodes(self) -> Iterator[tuple[str, Episode]]:
        """``(url, episode)`` of this worker's shards; bad shards raise or are skipped. A listed shard is
        checked against the manifest's sha256 first: nothing of a bad shard is used unless the manifest's
        per-sample digests pin the fault to samples, which are then skipped (or raised) by name."""
        for url, expected in self.my_shards():
            try:
                check = self._check(url)
            except DataError as exc:  # missing file
                self._fault(url, exc, expected or 1)
                continue
            bad: set[str] = set()
            if check is not None and not check.ok:
                error = DataError(check.message())
                if not check.located:
                    self._fault(url, error, expected or 1)
                    continue
                self._fault(url, error, len(check.bad) + len(check.missing))
                bad = set(check.bad)
            count = undecodable = 0
            try:
                for sample in read_samples(url):
                    if sample["__key__"] in bad:
                        continue
                    try:
                        episode = decode_episode(sample, url)
                    except DataError as exc:  # this sample breaks the schema (or holds NaN): it alone is lost
                        self._fault(url, exc, 1)
                        undecodable += 1
                        continue
                    with self._decoded_total.get_lock():
                        self._decoded_total.value += 1
                    yield url, episode
                    count += 1
                present = count + undecodable + len(bad)
                if expected is not None and present + (len(check.missing) if check else 0) != expected:
                    raise DataError(f"shard {url}: {present} samples, the manifest lists {expected} (truncated?)")
            except DataError as exc:
                if check is not None and check.ok and "the manifest lists" in str(exc):
                    # the file is the one the manifest's checksum names: the count in the manifest is wrong,
                    # every sample read is good; only listed samples beyond those present count as lost
                    self._fault(url, exc, max((expected or 0) - count - undecodable, 0))
                    continue
                if check is not None and not check.ok:  # already counted the located bad samples
                    self._fault(url, exc, 0)
                    continue
                read = count + undecodable
                self._fault(url, exc, max((expected or read + 1) - read, 1))

    def __iter__(self) -> Iterator[dict[str, Any]]:
        cfg = self.config
        info = torch.utils.data.get_worker_info()
        worker = f"{info.id}/{info.num_workers}" if info else "main"
        rng = random.Random(f"{cfg.seed}/{self.epoch}/{self.rank}/{worker}")
        buffer: list[dict[str, Any]] = []
        for url, episode in self.episodes():
            try:
                clips = episode_clips(episode, cfg, anchor_seed=zlib.crc32(
                    f"{cfg.seed}/{self.epoch}/{episode.meta['key']}".encode()))
            except FrameError as exc:  # a frame that does not decode: this sample is lost
                self._fault(url, DataError(f"shard {url}: sample {episode.meta['key']!r}: {exc}"), 1)
                continue
            for clip in clips:
                if cfg.shuffle_buffer == 0:
                    yield clip
                    continue
                buffer.append(clip)
                if len(buffer) >= cfg.shuffle_buffer:
                    yield buffer.pop(rng.randrange(len(buffer)))
        rng.shuffle(buffer)
        yield from buffer


def anchors(steps: int, cfg: ClipConfig, seed: int, family: str | None = None) -> list[int]:
    """Anchor steps ``t`` of the clips cut from an episode of ``steps`` steps (of world ``family``)."""
    if cfg.clips_per_episode == 0:
        return list(range(0, steps, cfg.stride))
    k = min(max(1, round(cfg.clips_per_episode * cfg.family_weights.get(family, 1.0))), steps)
    return sorted(random.Random(seed).sample(range(steps), k))


def episode_clips(episode: Episode, cfg: ClipConfig, anchor_seed: int = 0,
                  at: Sequence[int] | None = None) -> list[dict[str, Any]]:
    """The clips of one episode (anchors ``at``, or drawn by :func:`anchors`), frames decoded once."""
    steps, horizon = episode.steps, cfg.horizon
    rewards = episode.team_rewards()
    recorded = discounted_returns(rewards, cfg.gamma)
    at = anchors(steps, cfg, anchor_seed, world_family(episode.meta["world"])) if at is None else list(at)
    constraints = relabel_choices(episode, cfg)
    returns: dict[str, np.ndarray] = {}
    frame_cache: dict[int, torch.Tensor] = {}
    clips = []
    for t in at:
        if not 0 <= t < steps:
            raise IndexError(f"anchor {t} outside the episode's {steps} steps")
        constraint = random.Random(f"{anchor_seed}/{t}").choice(constraints) if constraints else None
        if constraint is not None and constraint not in returns:
            returns[constraint] = np.append(discounted_returns_under(episode, constraint, cfg.gamma), 0.0)
        mc = recorded if constraint is None else returns[constraint]
        start = t if cfg.convention == "forward" else max(0, t - horizon + 1)
        end = t + horizon  # first step after the H-step return window
        clip = window(episode, start, horizon, mc, frame_cache, cfg)
        if constraint is not None:
            clip["prompt"] = prompt_under(episode, constraint)
            if constraint != recorded_constraint(episode):
                clip["level"] = -1
        clip["value_index"] = torch.tensor(min(horizon, steps - t) - 1 if cfg.convention == "forward" else t - start)
        clip["return_h"] = torch.tensor(mc[t] - cfg.gamma ** horizon * mc[min(end, steps)], dtype=torch.float32)
        clip["terminal"] = torch.tensor(end >= steps)
        clip["mc_return"] = torch.tensor(mc[t], dtype=torch.float32)
        if cfg.bootstrap:
            b_start = end if cfg.convention == "forward" else t + 1
            if end >= steps:  # nothing to bootstrap from: all padding
                b_start = steps
            clip["bootstrap"] = window(episode, b_start, cfg.bootstrap_steps, mc, frame_cache, cfg)
            last = min(cfg.bootstrap_steps, steps - b_start) - 1  # forward: the whole clip; causal: t+H
            clip["bootstrap"]["value_index"] = torch.tensor(max(last, 0))
        clip["anchor"] = torch.tensor(t)
        clips.append(clip)
    return clips


def relabel_choices(episode: Episode, cfg: ClipConfig) -> list[str]:
    """The constraints a clip of ``episode`` may be relabelled to (none: it keeps its own)."""
    if not cfg.relabel or not has_reward_terms(episode) or cfg.constant_prompt is not None:
        return []
    return [c for c in constraint_family(episode) if c not in cfg.relabel_exclude]


@functools.lru_cache(maxsize=256)
def _layout(world: str, config: str) -> ObservationLayout | None:
    return observation_layout(world, **json.loads(config))


def episode_layout(meta: dict[str, Any]) -> ObservationLayout | None:
    """The observation layout of an episode's world with the config it was recorded with (``None``: a
    world the registry does not know, or one that declares none)."""
    return _layout(meta["world"], json.dumps(meta.get("world_config", {}), sort_keys=True))


def window(episode: Episode, start: int, length: int, mc: np.ndarray, frame_cache: dict[int, torch.Tensor],
           cfg: ClipConfig) -> dict[str, Any]:
    """Steps ``start .. start+length-1`` of ``episode``; steps outside it are zero with ``valid`` False."""
    steps, meta = episode.steps, episode.meta
    times = np.arange(start, start + length)
    valid = (times >= 0) & (times < steps)
    idx = np.clip(times, 0, steps - 1)
    zero = ~valid
    obs = episode.obs[idx].copy()
    obs[zero] = 0
    adjacency = episode.adjacency[idx].copy()
    adjacency[zero] = 0
    limit = meta["world_config"]["max_steps"]  # checked when the episode was decoded
    acted = times - 1 if cfg.actions == "previous" else times
    actions = action_features(episode.actions[np.clip(acted, 0, steps - 1)], meta)
    actions[zero | (acted < 0)] = 0
    out: dict[str, Any] = {
        "obs": torch.from_numpy(obs), "adjacency": torch.from_numpy(adjacency),
        "actions": torch.from_numpy(actions), "valid": torch.from_numpy(valid),
        "times": torch.from_numpy(np.where(valid, times, -1)),
        "time_left": torch.from_numpy(np.where(valid, np.maximum(limit - times, 0), 0).astype(np.float32)),
        "step_mc_return": torch.from_numpy(np.where(valid, mc[idx], 0.0).astype(np.float32)),
        "obs_mask": torch.from_numpy(episode.mask), "action_mask": torch.ones(actions.shape[-1], dtype=torch.bool),
        "prompt": meta["prompt"] if cfg.constant_prompt is None else cfg.constant_prompt, "world": meta["world"],
        "layout": episode_layout(meta),
        "level": meta["level"], "key": meta["key"],
    }
    if cfg.frames:
        frames = []
        for t, ok in zip(idx.tolist(), valid.tolist()):
            if t not in frame_cache:
                try:
                    frame = decode_png(episode.frames[t])
                except Exception as exc:  # PIL's UnidentifiedImageError, OSError, ...
                    raise FrameError(f"frame {t} does not decode: {type(exc).__name__}: {exc}") from exc
                frame_cache[t] = resize_frames(torch.from_numpy(frame), cfg.resolution)
            frames.append(frame_cache[t] if ok else torch.zeros_like(frame_cache[t]))
        out["frames"] = torch.stack(frames)
    return out


def action_features(actions: np.ndarray, meta: dict[str, Any]) -> np.ndarray:
    """``(..., n, d)`` float32 action features: one-hot for discrete actions, as recorded otherwise."""
    if meta["action"]["kind"] == "discrete":
        return np.eye(int(meta["action"]["dim"]), dtype=np.float32)[actions]
    return actions.astype(np.float32, copy=True)


def resize_frames(frames: torch.Tensor, resolution: int | None) -> torch.Tensor:
    """``(..., h, w, 3)`` uint8 -> ``(..., 3, r, r)`` uint8, antialiased bilinear resize in torch."""
    frames = frames.movedim(-1, -3)
    if resolution is None or frames.shape[-1] == resolution == frames.shape[-2]:
        return frames.contiguous()
    lead = frames.shape[:-3]
    flat = frames.reshape(-1, *frames.shape[-3:]).float()
    resized = F.interpolate(flat, size=(resolution, resolution), mode="bilinear", antialias=True, align_corners=False)
    return resized.round_().clamp_(0, 255).to(torch.uint8).reshape(*lead, 3, resolution, resolution)


def _pad(x: torch.Tensor, sizes: dict[int, int]) -> torch.Tensor:
    """Zero-pad the (negative) dims in ``sizes`` of ``x`` up to the given sizes."""
    pad = []
    for dim in range(-1, -x.ndim - 1, -1):  # F.pad order: last dim first
        pad += [0, sizes.get(dim, x.shape[dim]) - x.shape[dim]]
    return F.pad(x, pad)


def _collate_window(items: list[dict[str, Any]]) -> TensorDict:
    n = max(item["obs"].shape[-2] for item in items)
    p = max(item["obs"].shape[-1] for item in items)
    a = max(item["actions"].shape[-1] for item in items)
    sizes = {"obs": {-2: n, -1: p}, "obs_mask": {-2: n, -1: p}, "actions": {-2: n, -1: a},
             "adjacency": {-2: n, -1: n}, "action_mask": {-1: a}}
    out = {name: torch.stack([_pad(item[name], size) for item in items]) for name, size in sizes.items()}
    out["agent_mask"] = out["obs_mask"].any(-1)
    extra = tuple(name for name in ("frames", "value_index") if name in items[0])
    for name in ("valid", "times", "time_left", "step_mc_return") + extra:
        out[name] = torch.stack([item[name] for item in items])
    return TensorDict(out, batch_size=[len(items)])


def collate_clips(items: list[dict[str, Any]]) -> TensorDict:
    """Batch clips of possibly different worlds into one TensorDict ``[B]``.

    Agents are padded to the largest team, observation and action features to the widest world;
    ``agent_mask [B, n]``, ``obs_mask [B, n, p]`` and ``action_mask [B, a]`` mark what is real, ``valid
    [B, H]`` which steps lie inside the episode. Non-tensor fields (``prompt``, ``world``, ``key``) are
    ``NonTensorStack`` entries (reading one gives a list; slicing the batch slices them).
    """
    batch = _collate_window(items)
    for name in ("return_h", "terminal", "mc_return", "anchor", "level", "value_index"):
        if name in items[0]:
            batch[name] = torch.stack([torch.as_tensor(item[name]) for item in items])
    if "bootstrap" in items[0]:
        batch["bootstrap"] = _collate_window([item["bootstrap"] for item in items])
    for name in ("prompt", "world", "key", "layout"):
        batch[name] = NonTensorStack.from_list([item[name] for item in items])
        if "bootstrap" in items[0]:
            batch["bootstrap", name] = NonTensorStack.from_list([item[name] for item in items])
    return batch


def clip_loader(sources: Sequence[str] | str, config: ClipConfig | None = None, *, batch_size: int = 8,
                workers: int = 2, rank: int | None = None,
                world_size: int | None = None) -> torch.utils.data.DataLoader:
    """A ``DataLoader`` of batched clips (:func:`collate_clips`) over ``sources``."""
    dataset = ClipDataset(sources, config, rank=rank, world_size=world_size)
    return torch.utils.data.DataLoader(dataset, batch_size=batch_size, num_workers=workers,
                                       collate_fn=collate_clips, persistent_workers=False,
                                       prefetch_factor=4 if workers else None)
