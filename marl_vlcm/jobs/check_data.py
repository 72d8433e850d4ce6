"""``marl-vlcm check-data DIR``: verify a collected dataset (checksums, schema, counts, and that each step's
decomposed reward sums to the recorded one where the world stores it) and print its return statistics;
exits non-zero naming the shard and sample key at the first fault.

The manifest is not taken on trust: its episode and frame counts are compared with its shard list, with the
samples read and with the shard files on disk, and its config with the folder's ``collect.json``. A split
directory is checked whole: every world it should hold must be there and finished
(:func:`marl_vlcm.data.layout.split_datasets`)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING
from tqdm import tqdm

from marl_vlcm.data import DataError, decode_episode, decode_png, read_samples, verify_shard
from marl_vlcm.data.counterfactual import decomposition_error, has_reward_terms
from marl_vlcm.data.layout import MANIFEST, STAMP, differing_keys, split_datasets


@dataclass
class CheckDataConfig:
    """Attributes:
        dir: a dataset directory written by ``marl-vlcm collect`` (its ``manifest.json`` and shards), or a
            split directory holding one per world (``collect split=...``): each is checked.
        decode_frames: also decode every PNG frame (slower; checksums already cover the bytes).
    """

    dir: str = MISSING
    decode_frames: bool = False
    run_dir: str = "runs/check-data"


def check_dataset(directory: str | Path, decode_frames: bool = False) -> dict[str, Any]:
    """Validate every shard listed in the manifest, then the manifest's counts (:func:`check_counts`); raises
    :class:`DataError` on the first fault."""
    directory = Path(directory)
    manifest_path = directory / MANIFEST
    if not manifest_path.is_file():
        raise DataError(f"{directory}: no {MANIFEST} (not a dataset, or its collection is unfinished)")
    manifest = json.loads(manifest_path.read_text())
    check_origin(directory, manifest)
    returns: dict[int, list[float]] = {}
    samples = frames = decomposed = 0
    levels = {lv["level"]: lv["name"] for lv in manifest["levels"]}
    for shard in tqdm(manifest["shards"], desc=f"check-data {directory.name}", unit="shard", dynamic_ncols=True):
        path = directory / shard["name"]
        check = verify_shard(str(path), shard)  # names the bad samples when the manifest has their digests
        if not check.ok:
            raise DataError(check.message())
        count = 0
        for sample in read_samples(str(path)):
            episode = decode_episode(sample, str(path))
            meta = episode.meta
            if meta.get("world") != manifest["world"] or levels.get(meta.get("level")) != meta.get("level_name"):
                raise DataError(f"shard {path}: sample {meta['key']!r}: labelled world {meta.get('world')!r} level "
                                f"{meta.get('level')} {meta.get('level_name')!r}, but the manifest's level "
                                f"{meta.get('level')} of {manifest['world']!r} is {levels.get(meta.get('level'))!r} "
                                "(mislabelled)")
            fault = decomposition_error(episode)
            if fault is not None:
                raise DataError(f"shard {path}: sample {meta['key']!r} (episode {meta.get('episode', '?')}): {fault}")
            decomposed += has_reward_terms(episode)
            if decode_frames:
                resolution = episode.meta["resolution"]
                for t, png in enumerate(episode.frames):
                    try:
                        shape = decode_png(png).shape
                    except Exception as exc:
                        raise DataError(f"shard {path}: sample {episode.meta['key']!r}: frame {t}: {exc}") from exc
                    if shape != (resolution, resolution, 3):
                        raise DataError(f"shard {path}: sample {episode.meta['key']!r}: frame {t} has shape {shape}")
            returns.setdefault(int(episode.meta["level"]), []).append(episode.team_return())
            count += 1
            frames += episode.steps
        if count != shard["samples"]:
            raise DataError(f"shard {path}: {count} samples, the manifest lists {shard['samples']}")
        samples += count
    check_counts(directory, manifest, frames, returns)
    stats = {levels.get(lv, str(lv)): {"episodes": len(r), "mean": float(np.mean(r)), "std": float(np.std(r))}
             for lv, r in sorted(returns.items())}
    return {"dir": str(directory), "world": manifest["world"], "shards": len(manifest["shards"]),
            "samples": samples, "frames": frames, "decomposed_rewards": decomposed, "levels": stats}


def short(value: Any, limit: int = 80) -> str:
    """``repr(value)``, cut to ``limit`` characters (a level list in an error message)."""
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def check_origin(directory: Path, manifest: dict[str, Any]) -> None:
    """Raise :class:`DataError` when the manifest's config and the folder's ``collect.json`` are of two
    collections: two collections wrote into one folder (a mix of their shards is then likely), which the
    shard checksums alone would report as corruption."""
    stamp, config = directory / STAMP, manifest.get("config") or {}
    if not stamp.is_file() or not config:
        return
    saved = json.loads(stamp.read_text())
    differing = differing_keys(saved, config)
    if differing:
        raise DataError(f"{directory / MANIFEST}: its config and {STAMP} are of two collections (differing: "
                        + ", ".join(f"{k}: {short(saved.get(k))} in {STAMP}, {short(config.get(k))} in the manifest"
                                    for k in differing)
                        + "): two collections wrote into this folder; collect again into an empty out_dir")


def check_counts(directory: Path, manifest: dict[str, Any], frames: int, returns: dict[int, list[float]]) -> None:
    """Raise :class:`DataError` unless the manifest's counts are those of its shard list, of the samples read and
    of the folder: ``episodes`` equals the sum of its shards' sample counts and the collection's config
    (which also fixes the shard names), ``frames`` and each level's ``episodes`` those of the samples, and
    every shard file on disk is listed (a listed shard missing on disk is named by :func:`verify_shard`)."""
    shards = manifest.get("shards", [])
    names = [shard["name"] for shard in shards]
    listed = sum(int(shard["samples"]) for shard in shards)
    config = manifest.get("config") or {}
    faults = []
    if manifest.get("episodes") != listed:
        faults.append(f"episodes={manifest.get('episodes')} but its shards list {listed} samples")
    if config.get("episodes") is not None and config["episodes"] != listed:
        faults.append(f"its config collects episodes={config['episodes']} but its shards list {listed} samples")
    if config.get("episodes") and config.get("episodes_per_shard"):
        expected = [f"shard-{i:05d}.tar" for i in range(-(-config["episodes"] // config["episodes_per_shard"]))]
        if names != expected:
            faults.append(f"it lists {len(names)} shards ({', '.join(names[:3])}{', ...' if len(names) > 3 else ''}), "
                          f"but {config['episodes']} episodes in shards of {config['episodes_per_shard']} are "
                          f"{len(expected)} shards ({expected[0]} to {expected[-1]})")
    unlisted = sorted({p.name for p in directory.glob("shard-*.tar")} - set(names))
    if unlisted:
        faults.append(f"{', '.join(unlisted)} on disk, not listed in it")
    if manifest.get("frames") != frames:
        faults.append(f"frames={manifest.get('frames')} but its samples hold {frames} frames")
    for level in manifest.get("levels", []):
        counted = len(returns.get(level["level"], []))
        if level.get("episodes") != counted:
            faults.append(f"level {level['level']} ({level.get('name')!r}) lists episodes={level.get('episodes')}, "
                          f"its samples hold {counted}")
    if faults:
        raise DataError(f"{directory / MANIFEST}: " + "; ".join(faults))


def dataset_dirs(directory: str | Path) -> list[Path]:
    """``directory`` itself when it is a dataset, else the datasets of a split directory (sorted); a dataset
    directory without its manifest is left in, so that its check names what is missing. A split with a world
    unfinished, missing or not its own raises :class:`DataError` naming it."""
    directory = Path(directory)
    return split_datasets(directory) or [directory]


def run(cfg: CheckDataConfig) -> dict[str, Any]:
    reports = []
    try:
        directories = dataset_dirs(cfg.dir)
    except DataError as exc:
        raise SystemExit(f"check-data: FAILED: {exc}") from exc
    for directory in directories:
        try:
            report = check_dataset(directory, cfg.decode_frames)
        except DataError as exc:
            raise SystemExit(f"check-data: FAILED: {exc}") from exc
        print(f"{report['dir']}: {report['world']}: {report['shards']} shards, {report['samples']} episodes, "
              f"{report['frames']} frames"
              + (f", rewards decomposed by constraint in {report['decomposed_rewards']}"
                 if report["decomposed_rewards"] else "") + ": OK")
        for name, s in report["levels"].items():
            print(f"  {name:<16} {s['episodes']:5d} episodes  return {s['mean']:8.3f} ± {s['std']:.3f}")
        reports.append(report)
    return reports[0] if len(reports) == 1 else {"dir": cfg.dir, "datasets": reports}


def register_configs() -> None:
    """Store :class:`CheckDataConfig` as Hydra's ``check-data`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="check-data", node=CheckDataConfig)
