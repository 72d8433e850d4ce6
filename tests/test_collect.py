"""``collect`` into a folder: one collection at a time (a lock), and one collection per dataset folder (another
split, or a single world over a split, is refused before anything is written)."""

from __future__ import annotations

import fcntl
import hashlib
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest

from marl_vlcm import cli

from conftest import TINY_SPLIT, TWO_LEVELS, fails

TINY = ["episodes=4", "max_steps=10", "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS]
OOD = "worlds=[{env: offroad-3ag, name: offroad-3ag-t5, overrides: {map_size: 24, terrain_seed: 5}}]"


def tree(directory: Path) -> dict[str, str]:
    """sha256 of every file under ``directory``, hidden ones included."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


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
