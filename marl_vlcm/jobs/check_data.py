"""``marl-vlcm check-data DIR``: verify a collected dataset (checksums, schema, counts, and that each step's
decomposed reward sums to the recorded one where the world stores it) and print its return statistics;
exits non-zero naming the shard and sample key at the first fault."""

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

MANIFEST = "manifest.json"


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
    """Validate every shard listed in the manifest; raises :class:`DataError` on the first fault."""
    directory = Path(directory)
    manifest_path = directory / MANIFEST
    if not manifest_path.is_file():
        raise DataError(f"{directory}: no {MANIFEST} (not a dataset, or its collection is unfinished)")
    manifest = json.loads(manifest_path.read_text())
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
    stats = {levels.get(lv, str(lv)): {"episodes": len(r), "mean": float(np.mean(r)), "std": float(np.std(r))}
             for lv, r in sorted(returns.items())}
    return {"dir": str(directory), "world": manifest["world"], "shards": len(manifest["shards"]),
            "samples": samples, "frames": frames, "decomposed_rewards": decomposed, "levels": stats}


def dataset_dirs(directory: str | Path) -> list[Path]:
    """``directory`` itself when it is a dataset, else the datasets of a split directory (sorted); a dataset
    directory without its manifest is left in, so that its check names what is missing."""
    directory = Path(directory)
    worlds = sorted(p.parent for p in directory.glob(f"*/{MANIFEST}"))
    return worlds if worlds and not (directory / MANIFEST).is_file() else [directory]


def run(cfg: CheckDataConfig) -> dict[str, Any]:
    reports = []
    for directory in dataset_dirs(cfg.dir):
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
