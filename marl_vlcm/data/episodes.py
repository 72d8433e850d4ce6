"""The on-disk episode format of the MA-VLCM dataset: one WebDataset sample per episode.

A sample (key ``<world>-L<level>-E<episode>``) holds:

* ``meta.json``: schema version, world name and config (its ``max_steps`` is the time limit), prompt, policy
  level (index and name), seed,
  number of agents, observation and action layout, number of steps ``T``, frame resolution;
* ``arrays.npz`` (``np.savez_compressed``, loaded with ``allow_pickle=False``): ``obs (T, n, p)`` float32,
  ``mask (n, p)`` bool (valid agent/dims), ``actions`` int64 ``(T, n)`` (discrete) or float32
  ``(T, n, d)`` (continuous), ``rewards (n, T)`` float32 (the paper's ``R``), ``adjacency (T, n, n)`` uint8,
  ``terminated (T,)`` / ``truncated (T,)`` bool (set on the step that ended the episode),
  ``frame_offsets (T + 1,)`` int64; in a world with task constraints also ``reward_terms (n, T, K)`` float32,
  each step's reward decomposed into the base term and the term of every constraint of the world (names in
  ``meta.json`` ``reward_terms``, ``"base"`` first; the meta's ``prompts`` holds the prompt of each
  constraint), so the return under any prompt of the family is exact (:mod:`marl_vlcm.data.counterfactual`);
* ``frames.pngs``: the BEV frames ``I_t`` seen before actions ``a_t``, one lossless PNG per step,
  concatenated (frame ``t`` is bytes ``frame_offsets[t]:frame_offsets[t+1]``). One tar member per
  episode rather than one per frame: tar pads every member to 512-byte blocks plus a 512-byte header,
  which more than doubled the size of small frames.

PNG rather than a video codec: BEV rasters are flat colours with one-pixel markers that lossy codecs
(chroma subsampling, DCT) smear; PNG is lossless, compresses them well, needs no extra dependency
and lets the loader decode only the frames of the clips it samples.
"""

from __future__ import annotations

import hashlib
import io
import json
import tarfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from marl_vlcm.io import sha256  # noqa: F401  (re-exported: the shards' and manifests' hashes)

SCHEMA_VERSION = 1
ARRAY_KEYS = ("obs", "mask", "actions", "rewards", "adjacency", "terminated", "truncated")
OPTIONAL_ARRAY_KEYS = ("reward_terms",)  # stored only by worlds with task constraints
ACTION_KINDS = ("discrete", "continuous")


class DataError(RuntimeError):
    """Bad data: the message names the shard and the sample key."""


@dataclass
class Episode:
    """One recorded episode (see the module docstring for shapes)."""

    meta: dict[str, Any]
    obs: np.ndarray
    mask: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    adjacency: np.ndarray
    terminated: np.ndarray
    truncated: np.ndarray
    frames: list[bytes | memoryview] = field(default_factory=list)  # PNG bytes, one per step
    reward_terms: np.ndarray | None = None  # (n, T, K) float32: base term, then each constraint's

    @property
    def steps(self) -> int:
        return int(self.obs.shape[0])

    def team_rewards(self) -> np.ndarray:
        """``(T,)`` team reward: the mean per-agent reward over valid agents (the paper's team reward)."""
        agents = self.mask.any(-1)
        return self.rewards[agents].mean(0).astype(np.float64)

    def team_return(self) -> float:
        """Undiscounted team return of the episode."""
        return float(self.team_rewards().sum())


def encode_png(frame: np.ndarray) -> bytes:
    """Lossless PNG of a ``(h, w, 3)`` uint8 frame."""
    from PIL import Image

    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="PNG", compress_level=6)
    return buffer.getvalue()


def decode_png(data: bytes | memoryview) -> np.ndarray:
    """``(h, w, 3)`` uint8 frame from PNG bytes."""
    from PIL import Image

    with Image.open(io.BytesIO(data)) as image:
        return np.array(image.convert("RGB"))


def encode_episode(key: str, episode: Episode) -> dict[str, Any]:
    """The WebDataset sample (``__key__`` plus one bytes entry per file) of ``episode``."""
    if "." in key or "/" in key:
        raise ValueError(f"sample key {key!r} is invalid: it must not contain '.' or '/'")
    arrays = io.BytesIO()
    offsets = np.cumsum([0] + [len(png) for png in episode.frames], dtype=np.int64)
    optional = {name: getattr(episode, name) for name in OPTIONAL_ARRAY_KEYS if getattr(episode, name) is not None}
    np.savez_compressed(arrays, frame_offsets=offsets, **{name: getattr(episode, name) for name in ARRAY_KEYS},
                        **optional)
    return {"__key__": key, "meta.json": json.dumps(episode.meta, sort_keys=True).encode(),
            "arrays.npz": arrays.getvalue(), "frames.pngs": b"".join(episode.frames)}


def decode_episode(sample: dict[str, Any], url: str = "?") -> Episode:
    """Parse and validate one raw sample; :class:`DataError` names ``url`` and the key on any fault."""
    key = sample.get("__key__", "?")
    try:
        meta = json.loads(sample["meta.json"])
        version = meta.get("schema_version")
        if version != SCHEMA_VERSION:
            raise ValueError(f"schema_version {version!r} is not supported (expected {SCHEMA_VERSION})")
        with np.load(io.BytesIO(sample["arrays.npz"]), allow_pickle=False) as npz:
            arrays = {name: npz[name] for name in ARRAY_KEYS}
            arrays.update({name: npz[name] for name in OPTIONAL_ARRAY_KEYS if name in npz.files})
            offsets = npz["frame_offsets"]
        blob = sample["frames.pngs"]
        if len(offsets) != int(meta["steps"]) + 1 or offsets[-1] != len(blob):
            raise ValueError(f"frame_offsets do not match frames.pngs ({len(blob)} bytes)")
        view = memoryview(blob)
        frames = [view[a:b] for a, b in zip(offsets[:-1].tolist(), offsets[1:].tolist())]
        episode = Episode(meta={**meta, "key": key}, frames=frames, **arrays)
        check_episode(episode)
    except DataError:
        raise
    except KeyError as exc:
        raise DataError(f"shard {url}: sample {key!r}: missing entry {exc}") from exc
    except Exception as exc:  # zip CRC, JSON, shape faults
        raise DataError(f"shard {url}: sample {key!r}: {type(exc).__name__}: {exc}") from exc
    return episode


def check_episode(episode: Episode) -> None:
    """Raise ``ValueError`` naming the first array whose shape or dtype breaks the schema."""
    meta = episode.meta
    steps, n, p = int(meta["steps"]), int(meta["n_agents"]), int(meta["obs_dim"])
    kind, action_dim = meta["action"]["kind"], int(meta["action"]["dim"])
    if kind not in ACTION_KINDS:
        raise ValueError(f"action kind {kind!r} is invalid; valid: {', '.join(ACTION_KINDS)}")
    if not isinstance(meta.get("world_config", {}).get("max_steps"), int):
        raise ValueError("meta.json world_config has no integer max_steps (the episode's time limit)")
    expected = {
        "obs": ((steps, n, p), np.float32), "mask": ((n, p), np.bool_),
        "actions": ((steps, n) if kind == "discrete" else (steps, n, action_dim),
                    np.int64 if kind == "discrete" else np.float32),
        "rewards": ((n, steps), np.float32), "adjacency": ((steps, n, n), np.uint8),
        "terminated": ((steps,), np.bool_), "truncated": ((steps,), np.bool_),
    }
    for name, (shape, dtype) in expected.items():
        array = getattr(episode, name)
        if array.shape != shape or array.dtype != dtype:
            raise ValueError(f"{name} has shape {array.shape} and dtype {array.dtype}; "
                             f"expected {shape} {np.dtype(dtype)}")
    if episode.reward_terms is not None:
        names = meta.get("reward_terms")
        if not isinstance(names, list) or not names or names[0] != "base":
            raise ValueError(f"reward_terms is stored but meta.json reward_terms is {names!r}; expected the term "
                             "names, 'base' first")
        shape = (n, steps, len(names))
        if episode.reward_terms.shape != shape or episode.reward_terms.dtype != np.float32:
            raise ValueError(f"reward_terms has shape {episode.reward_terms.shape} and dtype "
                             f"{episode.reward_terms.dtype}; expected {shape} float32")
    for name in ("obs", "rewards", "actions", "reward_terms"):
        array = getattr(episode, name)
        if array is None:
            continue
        if array.dtype.kind == "f" and not np.isfinite(array).all():
            raise ValueError(f"{name} holds non-finite values (first at index "
                             f"{tuple(int(i) for i in np.argwhere(~np.isfinite(array))[0])})")
    if len(episode.frames) != steps:
        raise ValueError(f"{len(episode.frames)} frames for {steps} steps")
    ends = episode.terminated | episode.truncated
    if steps == 0 or not ends[-1] or ends[:-1].any():
        raise ValueError("terminated/truncated must be set on the last step only")


def write_shard(path: str, samples: list[dict[str, Any]]) -> None:
    """Write ``samples`` as one uncompressed tar (WebDataset layout) at ``path``, sorted within a sample."""
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        for sample in samples:
            key = sample["__key__"]
            for name in sorted(n for n in sample if not n.startswith("__")):
                data = sample[name]
                info = tarfile.TarInfo(f"{key}.{name}")
                info.size, info.mode, info.mtime = len(data), 0o444, 0
                tar.addfile(info, io.BytesIO(data))


def read_samples(url: str) -> Iterator[dict[str, Any]]:
    """Raw samples of one shard (a local path or any URL WebDataset opens); faults raise
    :class:`DataError` naming the shard and the last key read."""
    import webdataset as wds

    key = None
    try:
        for sample in wds.tarfile_samples([{"url": url}]):
            key = sample["__key__"]
            yield sample
    except DataError:
        raise
    except Exception as exc:
        where = f"after sample {key!r}" if key else "at its first sample"
        raise DataError(f"shard {url}: unreadable {where}: {type(exc).__name__}: {exc}") from exc


def sample_digest(sample: dict[str, Any]) -> str:
    """sha256 of one raw sample (its key and every entry's name and bytes): the manifest records it per
    sample, so a shard whose checksum fails can say which sample is bad."""
    digest = hashlib.sha256(str(sample["__key__"]).encode())
    for name in sorted(n for n in sample if not n.startswith("__")):
        data = bytes(sample[name])
        digest.update(f"\0{name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


@dataclass
class ShardCheck:
    """What :func:`verify_shard` found: ``bad`` maps sample keys to what is wrong with them; ``missing``
    lists listed samples the shard lacks; ``whole`` is set when the fault could not be pinned to samples."""

    path: str
    ok: bool = True
    bad: dict[str, str] = field(default_factory=dict)
    missing: list[str] = field(default_factory=list)
    whole: str | None = None
    located: bool = False  # the bad part is exactly ``bad`` + ``missing``; the other samples are good

    def message(self) -> str:
        parts = [f"sample {k!r}: {why}" for k, why in list(self.bad.items())[:5]]
        if len(self.bad) > 5:
            parts.append(f"{len(self.bad) - 5} more bad sample(s)")
        if self.missing:
            parts.append(f"{len(self.missing)} listed sample(s) missing ({', '.join(map(repr, self.missing[:3]))}"
                         f"{', ...' if len(self.missing) > 3 else ''})")
        if self.whole:
            parts.append(self.whole)
        return f"shard {self.path}: sha256 mismatch (corrupted or modified): " + "; ".join(parts)


def verify_shard(path: str, entry: dict[str, Any]) -> ShardCheck:
    """Check a shard file against its manifest entry (``sha256``, and the per-sample digests
    ``sample_sha256`` that locate a fault to samples). A missing file raises :class:`DataError`."""
    import os

    if not os.path.isfile(path):
        raise DataError(f"shard {path}: missing (listed in the manifest)")
    check = ShardCheck(path)
    if sha256(path) == entry["sha256"]:
        return check
    check.ok = False
    digests: dict[str, str] | None = entry.get("sample_sha256")
    seen: set[str] = set()
    try:
        for sample in read_samples(path):
            key = sample["__key__"]
            seen.add(key)
            if digests is None:
                try:
                    decode_episode(sample, path)
                except DataError as exc:
                    check.bad[key] = str(exc).split(f"sample {key!r}: ", 1)[-1]
            elif key not in digests:
                check.bad[key] = "not listed in the manifest"
            elif sample_digest(sample) != digests[key]:
                check.bad[key] = "differs from its recorded digest (corrupted or edited)"
    except DataError as exc:
        check.whole = f"unreadable past some point ({str(exc).split(': ', 2)[-1]})"
    if digests is not None:
        check.missing = [key for key in digests if key not in seen]
        check.located = bool(check.bad or check.missing)
        if not check.located:
            check.whole = "every sample matches its recorded digest: the manifest's shard checksum was edited"
    elif not check.bad:
        check.whole = check.whole or "the manifest has no per-sample digests to locate the fault"
    return check
