"""How a collected dataset lies on disk, and the check that a split's worlds are all there and finished.

A one-world dataset is a folder with ``manifest.json`` (written last, when every shard is), ``collect.json``
(the collection's config, written first) and its shards. A split (``collect worlds=[...]``) is a folder with
``split.json`` (every world's config, written before the first world starts) and one such folder per world.
A reader of a split takes its worlds only when every world of ``split.json`` has its manifest and no other
world folder is there: a collection stopped during a later world, or a world folder copied in, is not read as
the worlds that happen to be finished. Standard library only."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from marl_vlcm.data.episodes import DataError

MANIFEST = "manifest.json"
STAMP = "collect.json"
SPLIT = "split.json"
# files a collection writes into a dataset folder, besides its manifest: a folder holding one is a world
_COLLECTION_FILES = (MANIFEST, STAMP)
_SHARD_GLOBS = ("shard-*.tar", "shard-*.json")


def collection_files(directory: str | Path) -> list[str]:
    """The collection's files at the top of ``directory`` (``collect.json``, ``manifest.json``, ``shard-*.tar``,
    ``shard-*.json``; patterns for the shards), ``[]`` for a folder that is not a dataset."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return [name for name in _COLLECTION_FILES if (directory / name).is_file()] + \
        [pattern for pattern in _SHARD_GLOBS if any(directory.glob(pattern))]


def world_dirs(directory: str | Path) -> list[Path]:
    """The sub-folders of ``directory`` that hold a collection's files (finished or not), sorted."""
    directory = Path(directory)
    if not directory.is_dir():
        return []
    return sorted(p for p in directory.iterdir() if p.is_dir() and collection_files(p))


def read_split(directory: str | Path) -> dict[str, Any] | None:
    """``split.json`` of a split directory (``None`` when it has none, e.g. a one-world dataset)."""
    path = Path(directory) / SPLIT
    if not path.is_file():
        return None
    try:
        record = json.loads(path.read_text())
    except ValueError as exc:
        raise DataError(f"{path} is not valid JSON ({exc}): the file is damaged or was edited") from exc
    if not isinstance(record, dict) or not isinstance(record.get("worlds"), dict):
        raise DataError(f"{path}: expected {{'worlds': {{name: config}}}}, got {str(record)[:200]}")
    return record


def comparable(config: dict[str, Any]) -> dict[str, Any]:
    """A collection config (``collect.json``, a manifest's ``config``, a ``split.json`` world) as compared: the
    pilot's ``level_order`` left out, the levels sorted by name (the pilot may reorder them)."""
    return {**{k: v for k, v in config.items() if k != "level_order"},
            "levels": sorted(config.get("levels", []), key=lambda lv: str(lv.get("name")))}


def differing_keys(a: dict[str, Any], b: dict[str, Any]) -> list[str]:
    """The top-level keys in which two collection configs differ (see :func:`comparable`)."""
    a, b = comparable(a), comparable(b)
    return sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))


def split_datasets(directory: str | Path) -> list[Path]:
    """The world folders of the split ``directory``, each a finished dataset; ``[]`` when ``directory`` is no
    split (a one-world dataset, or a folder holding no dataset). Raises :class:`DataError` naming every world
    that is unfinished (its shards or ``collect.json`` and no ``manifest.json``), that ``split.json`` lists and
    the folder lacks, that ``split.json`` does not list, or whose manifest is of another config than the one
    ``split.json`` records."""
    directory = Path(directory)
    if (directory / MANIFEST).is_file():
        return []
    record = read_split(directory)
    worlds = {p.name: p for p in world_dirs(directory)}
    if record is None and not worlds:
        return []
    listed = dict(record["worlds"]) if record is not None else {name: None for name in worlds}
    faults = []
    for name in sorted(set(listed) | set(worlds)):
        path = directory / name
        if name not in listed:
            state = "" if (path / MANIFEST).is_file() else f" is unfinished (no {MANIFEST}) and"
            faults.append(f"world {name} ({', '.join(collection_files(path))}){state} is not one of the worlds "
                          f"{SPLIT} lists ({', '.join(sorted(listed))}): a folder copied in from elsewhere")
        elif name not in worlds:
            faults.append(f"world {name} is not collected ({SPLIT} lists it, {path} holds no collection)")
        elif not (path / MANIFEST).is_file():
            faults.append(f"world {name} is unfinished ({', '.join(collection_files(path))}, no {MANIFEST})")
        elif listed[name] is not None:
            try:
                config = json.loads((path / MANIFEST).read_text()).get("config", {})
            except ValueError as exc:
                raise DataError(f"{path / MANIFEST} is not valid JSON ({exc}): the file is damaged") from exc
            if differing_keys(config, listed[name]):
                faults.append(f"world {name}'s {MANIFEST} is of another collection than the one {SPLIT} records")
    if faults:
        raise DataError(f"{directory}: split dataset incomplete: " + "; ".join(faults) + ": resume the collection "
                        "with its arguments (a restart collects only what is missing), or remove what does not "
                        "belong")
    return [worlds[name] for name in sorted(listed)]
