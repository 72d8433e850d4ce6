"""``collect`` into a folder: one collection at a time (a lock), and one collection per dataset folder (another
split, or a single world over a split, is refused before anything is written)."""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import signal
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.data import DataError
from marl_vlcm.jobs import collect
from marl_vlcm.jobs.check_data import check_dataset

from conftest import (
    COLLECT,
    LEVELS,
    TINY_SPLIT,
    TWO_LEVELS,
    clips,
    collect_dataset,
    copy_dataset,
    driver,
    fails,
    shard_digests,
    tree,
)

TINY = ["episodes=4", "max_steps=10", "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS]
OOD = "worlds=[{env: offroad-3ag, name: offroad-3ag-t5, overrides: {map_size: 24, terrain_seed: 5}}]"


def dead_pid() -> int:
    child = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    return int(child.stdout)


def test_a_second_collect_into_a_folder_in_use_is_refused(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    """Another process holding the folder's lock (a collect still running) refuses the job before it writes
    anything, its config.yaml included; a lock file its dead holder left does not."""
    data = Path(shutil.copytree(tiny_dataset(), tmp_path / "data"))
    same = ["collect", "env=offroad-2ag", f"out_dir={data}", "episodes=4", "+overrides.max_steps=10",
            "+overrides.map_size=24", "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS]
    lock = data / ".collect.lock"
    holder = os.open(lock, os.O_RDWR | os.O_CREAT)
    try:
        fcntl.flock(holder, fcntl.LOCK_EX | fcntl.LOCK_NB)
        os.write(holder, b"4242\n")
        before = tree(data)
        fails(same, capsys, rf"out_dir={data} is in use by another `marl-vlcm collect` \(pid 4242")
        assert tree(data) == before
        fresh = tmp_path / "fresh"
        fresh.mkdir()
        os.rename(lock, fresh / ".collect.lock")  # the holder's folder, before it has written anything
        fails(["collect", "env=offroad-2ag", f"out_dir={fresh}", *TINY], capsys, r"in use by .*pid 4242")
        assert [p.name for p in fresh.iterdir()] == [".collect.lock"]
    finally:
        os.close(holder)
    (data / ".collect.lock").write_text(f"{dead_pid()}\n")  # left by a killed collect: stale
    cli.main(same)
    assert tree(data).keys() == before.keys() - {".collect.lock"}  # the same files, the lock released


def test_another_collection_into_a_dataset_folder_is_refused(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                             capsys: pytest.CaptureFixture) -> None:
    """A split (worlds=[...]) into a folder holding another split or a one-world dataset, and a one-world
    collection into a split's folder, are refused naming the differing keys, before anything is written."""
    split = Path(shutil.copytree(tiny_dataset("offroad-2ag", *TINY_SPLIT), tmp_path / "split"))
    single = Path(shutil.copytree(tiny_dataset(), tmp_path / "single"))
    before = {split: tree(split), single: tree(single)}
    fails(["collect", OOD, f"out_dir={split}", *TINY], capsys,
          rf"out_dir={split} holds a collection with another config .*worlds: \['offroad-2ag', 'offroad-3ag'\] -> "
          r"\['offroad-3ag-t5'\]")
    fails(["collect", TINY_SPLIT[1], f"out_dir={split}", *TINY, "seed=1"], capsys,
          r"another config .*worlds\.offroad-2ag\.seed: 0 -> 1")
    fails(["collect", "env=offroad-2ag", "+overrides.map_size=24", f"out_dir={split}", *TINY], capsys,
          rf"out_dir={split} holds a split collection \(worlds offroad-2ag, offroad-3ag\)")
    fails(["collect", OOD, f"out_dir={single}", *TINY], capsys,
          rf"out_dir={single} holds a one-world collection of offroad-2ag")
    assert tree(split) == before[split] and tree(single) == before[single]
    cli.main(["collect", "env=offroad-2ag", f"out_dir={split}", "episodes=4", "+overrides.max_steps=10",
              "+overrides.map_size=24", "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS, *TINY_SPLIT])
    after = tree(split)  # the same split again: verified shard by shard, its data unchanged
    assert all(after[name] == digest for name, digest in before[split].items() if name.endswith((".tar", ".json")))
    more = TINY_SPLIT[1].replace("}]", "}, {env: offroad-3ag, name: offroad-3ag-t5, "
                                       "overrides: {map_size: 24, terrain_seed: 5}}]")
    cli.main(["collect", more, f"out_dir={split}", *TINY])  # a split extended by a world: the folder holds it all
    assert sorted(json.loads((split / "split.json").read_text())["worlds"]) == \
        ["offroad-2ag", "offroad-3ag", "offroad-3ag-t5"]
    assert tree(split)["offroad-2ag/shard-00000.tar"] == before[split]["offroad-2ag/shard-00000.tar"]


COLLECT_WRITES = 3 + 2 * 3 + 1  # config.yaml, collect.json, (sidecar, shard) x 3, manifest (+ plot)


@pytest.mark.faults
def test_restart_with_another_pilot_keeps_level_labels(dataset: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "restarted"
    original, calls = collect.WorldCollector.shard, {"n": 0}

    def killed_after_two(self, index, bar):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return original(self, index, bar)

    monkeypatch.setattr(collect.WorldCollector, "shard", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(out)
    monkeypatch.setattr(collect.WorldCollector, "shard", original)
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=0", *LEVELS])  # restarted without the pilot
    assert shard_digests(out) == shard_digests(dataset)
    manifest, reference = (json.loads((d / "manifest.json").read_text()) for d in (out, dataset))
    assert manifest["levels"] == [{**lv, **{k: manifest["levels"][i][k] for k in ("episodes_per_s", "steps_per_s")}}
                                  for i, lv in enumerate(reference["levels"])]
    check_dataset(out)


@pytest.mark.faults
def test_collect_killed_during_a_shard_write_resumes_to_identical_shards(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    job = [*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS]
    first = driver("mid", "4", *job)  # writes: config.yaml, collect.json, sidecar 0, shard 0 (killed)
    assert first.returncode == -signal.SIGKILL
    assert any(p.name.startswith(".shard-00000.tar.tmp") for p in out.iterdir())
    final = driver("none", "0", *job)
    assert final.returncode == 0, final.stderr[-2000:]
    assert shard_digests(out) == shard_digests(dataset)
    assert not [p for p in out.iterdir() if ".tmp" in p.name]


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", range(2, COLLECT_WRITES))
def test_collect_killed_anywhere_resumes_to_identical_shards(dataset: Path, tmp_path: Path, mode: str,
                                                              n: int) -> None:
    out = tmp_path / "killed"
    job = [*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS]
    driver(mode, str(n), *job)
    if (out / "collect.json").exists():  # the level order is saved: a restart may use any pilot setting
        job = [a if a != "pilot_episodes=2" else f"pilot_episodes={n % 3}" for a in job]
    final = driver("none", "0", *job)
    assert final.returncode == 0, final.stderr[-2000:]
    assert shard_digests(out) == shard_digests(dataset)
    check_dataset(out, decode_frames=True)


@pytest.mark.faults
@pytest.mark.slow
def test_full_tmpfs_during_a_shard_write(tmp_path: Path) -> None:
    """A real size-limited file system (a 256 KiB tmpfs; needs mount rights, else skipped)."""
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        with pytest.raises(OSError, match=rf"no space left on device while writing {mount}/shard-00000\.tar"):
            collect.run(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), {
                "env": "offroad-2ag", "out_dir": str(mount), "episodes": 6, "episodes_per_shard": 6,
                "pilot_episodes": 0, "overrides": {"max_steps": 60, "map_size": 24}, "resolution": 128,
                "levels": [{"name": "random", "kind": "random"}, {"name": "expert"}]})))
        assert not (mount / "shard-00000.tar").exists() and not [p for p in mount.iterdir() if ".tmp" in p.name]
        from marl_vlcm.checkpoint import save_checkpoint

        with pytest.raises(OSError, match=rf"no space left on device while writing {mount}/checkpoint\.pt"):
            save_checkpoint(mount / "checkpoint.pt", {"weights": torch.zeros(200_000)})
    finally:
        subprocess.run(["umount", str(mount)], check=False)


@pytest.mark.faults
@pytest.mark.slow
def test_non_finite_data_is_refused_when_collected_and_when_loaded(dataset: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A NaN observation is never written as good, and one in a shard (with matching checksums) is named."""

    from marl_vlcm.data import decode_episode, encode_episode, read_samples, sample_digest, sha256

    bad = copy_dataset(dataset, tmp_path / "bad")
    shard = bad / "shard-00001.tar"
    samples = list(read_samples(str(shard)))
    episode = decode_episode(samples[1], str(shard))
    episode.obs = episode.obs.copy()
    episode.obs[3, 0, 0] = np.nan
    samples[1] = encode_episode(samples[1]["__key__"], episode)
    samples = [{k: v for k, v in sample.items() if k == "__key__" or not k.startswith("__")} for sample in samples]
    from marl_vlcm.data import write_shard

    write_shard(str(shard), samples)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["shards"][1].update(sha256=sha256(str(shard)), bytes=shard.stat().st_size,
                                 sample_sha256={s["__key__"]: sample_digest(s) for s in samples})
    (bad / "manifest.json").write_text(json.dumps(manifest))
    key = samples[1]["__key__"]
    with pytest.raises(DataError, match=rf"shard-00001\.tar: sample '{key}': .*obs holds non-finite values"):
        clips(bad)
    good, loader = clips(bad, on_error="skip")
    assert sum(loader.skipped.values()) >= 1 and all(torch.isfinite(c["obs"]).all() for c in good)
    original = collect.record_episode

    def poisoned(env, policy, seed, frames=True):
        episode = original(env, policy, seed, frames)
        episode.rewards[:] = np.inf
        return episode

    monkeypatch.setattr(collect, "record_episode", poisoned)
    out = tmp_path / "poisoned"
    with pytest.raises(ValueError, match="rewards holds non-finite values"):
        collect.run(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), {
            "env": "offroad-2ag", "out_dir": str(out), "episodes": 2, "episodes_per_shard": 2, "pilot_episodes": 0,
            "overrides": {"max_steps": 6, "map_size": 24}, "levels": [{"name": "random", "kind": "random"},
                                                                      {"name": "expert"}]})))
    assert not list(out.glob("shard-*"))
