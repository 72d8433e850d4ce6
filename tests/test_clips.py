"""The clip loader (:mod:`marl_vlcm.data.clips`) over recorded shards: it verifies the manifest, naming the
shard and sample, and skips or names every corruption."""

from __future__ import annotations

import io
import json
import tarfile
from pathlib import Path

import pytest

from marl_vlcm import cli
from marl_vlcm.data import DataError

from conftest import clips, copy_dataset, flip


def members(path: Path) -> list[tuple[tarfile.TarInfo, bytes]]:
    with tarfile.open(path) as tar:
        return [(m, tar.extractfile(m).read()) for m in tar.getmembers()]


def rewrite_tar(path: Path, items: list[tuple[tarfile.TarInfo, bytes]]) -> None:
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        for info, data in items:
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def relabel(path: Path, sample: int = 1) -> str:
    """Rewrite the ``sample``-th sample's ``meta.json`` with another (valid) level; its key."""
    items = members(path)
    metas = [i for i, (m, _) in enumerate(items) if m.name.endswith("meta.json")]
    info, data = items[metas[sample]]
    meta = json.loads(data)
    meta["level"], meta["level_name"] = 1 - meta["level"], "expert" if meta["level_name"] == "random" else "random"
    items[metas[sample]] = (info, json.dumps(meta, sort_keys=True).encode())
    rewrite_tar(path, items)
    return info.name.split(".")[0]


def edit_manifest(directory: Path, **shard0) -> None:
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["shards"][0].update(shard0)
    (directory / "manifest.json").write_text(json.dumps(manifest))


CORRUPTIONS = ["truncate", "flip-frames", "flip-arrays", "flip-meta", "relabel-meta", "delete", "manifest-sha",
               "manifest-count-low", "manifest-count-high", "manifest-level"]


def apply(fault: str, directory: Path) -> tuple[str, int]:
    """Corrupt shard 1 of ``directory``; the pattern an error must match and the samples it loses."""
    shard = directory / "shard-00001.tar"
    if fault == "truncate":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size * 3 // 4])
        return r"shard-00001\.tar.*sha256 mismatch.*(missing|sample)", 1
    if fault.startswith("flip-"):
        key = flip(shard, {"frames": "frames.pngs", "arrays": "arrays.npz", "meta": "meta.json"}[fault[5:]])
        return rf"shard-00001\.tar.*{key}", 1
    if fault == "relabel-meta":
        return rf"shard-00001\.tar.*{relabel(shard)}", 1
    if fault == "delete":
        shard.unlink()
        return r"shard-00001\.tar: missing", 2
    manifest = json.loads((directory / "manifest.json").read_text())
    entry = manifest["shards"][1]
    if fault == "manifest-sha":
        entry["sha256"] = "0" * 64
        pattern, lost = r"shard-00001\.tar.*checksum was edited", 2
    elif fault == "manifest-count-low":
        entry["samples"] = 1
        pattern, lost = r"shard-00001\.tar: 2 samples, the manifest lists 1", 0
    elif fault == "manifest-count-high":
        entry["samples"] = 3
        pattern, lost = r"shard-00001\.tar: 2 samples, the manifest lists 3", 1
    else:  # manifest-level: level names swapped
        manifest["levels"][0]["name"], manifest["levels"][1]["name"] = (manifest["levels"][1]["name"],
                                                                      manifest["levels"][0]["name"])
        pattern, lost = r"shard-0000\d\.tar: sample .*mislabelled", None
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return pattern, lost


@pytest.mark.faults
def test_corrupt_frame_is_named_and_skipped(dataset: Path, tmp_path: Path) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    key = flip(bad / "shard-00001.tar", "frames.pngs")
    for source in (bad, bad / "shard-00001.tar"):  # with its manifest, and as a bare shard
        with pytest.raises(DataError, match=rf"shard-00001\.tar.*{key}"):
            clips(source)
        good, loader = clips(source, on_error="skip")
        assert sum(loader.skipped.values()) == 1 and len(good) == (5 if source == bad else 1)
    with pytest.raises(SystemExit, match=rf"shard-00001\.tar.*{key}"):
        cli.main(["check-data", str(bad)])


@pytest.mark.faults
@pytest.mark.parametrize("fault", ["meta", "arrays", "checksum", "count"])
def test_loader_verifies_the_manifest(dataset: Path, tmp_path: Path, fault: str) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    shard = bad / "shard-00000.tar"
    key = {"meta": lambda: relabel(shard), "arrays": lambda: flip(shard, "arrays.npz"),
           "checksum": lambda: edit_manifest(bad, sha256="0" * 64),
           "count": lambda: edit_manifest(bad, samples=1)}[fault]()
    pattern = {"meta": rf"shard-00000\.tar.*{key}.*digest", "arrays": rf"shard-00000\.tar.*{key}",
               "checksum": r"shard-00000\.tar.*checksum was edited",
               "count": r"shard-00000\.tar: 2 samples, the manifest lists 1"}
    with pytest.raises(DataError, match=pattern[fault]):
        clips(bad)
    with pytest.raises(SystemExit, match=pattern[fault]):
        cli.main(["check-data", str(bad)])
    good, loader = clips(bad, on_error="skip")
    lost = {"meta": 1, "arrays": 1, "checksum": 2, "count": 0}[fault]
    assert sum(loader.skipped.values()) == lost and len(good) == 6 - lost
    assert all(c["level"] == int(c["key"].split("-L")[1][:2]) for c in good)  # nothing mislabelled is used


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("fault", CORRUPTIONS)
def test_every_corruption_is_recovered_or_named(dataset: Path, tmp_path: Path, fault: str) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    pattern, lost = apply(fault, bad)
    with pytest.raises(SystemExit, match=pattern):
        cli.main(["check-data", str(bad)])
    if lost is None:  # a manifest-only fault the shards cannot show: check-data reports it
        return
    with pytest.raises(DataError, match=r"shard-00001\.tar"):
        clips(bad)
    good, loader = clips(bad, on_error="skip")
    present = 6 if fault == "manifest-count-high" else 6 - lost  # a listed sample that never existed is lost
    assert sum(loader.skipped.values()) == lost and len(good) == present
    assert all(c["level"] == int(c["key"].split("-L")[1][:2]) for c in good)
