"""``check-data``: a split whose worlds are not all finished fails, and a manifest's counts are checked against
its shard list, the samples read and the shard files on disk."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from marl_vlcm import cli
from marl_vlcm.data import DataError
from marl_vlcm.jobs.check_data import check_dataset

from conftest import TINY_SPLIT


def edit_manifest(directory: Path, **changes) -> None:
    manifest = json.loads((directory / "manifest.json").read_text())
    (directory / "manifest.json").write_text(json.dumps({**manifest, **changes}, indent=1))


def test_a_split_with_an_unfinished_world_fails_naming_it(tiny_dataset: Callable[..., Path], tmp_path: Path) -> None:
    split = tiny_dataset("offroad-2ag", *TINY_SPLIT)
    cli.main(["check-data", str(split)])  # both worlds finished: OK
    stopped = Path(shutil.copytree(split, tmp_path / "stopped"))  # stopped during its second world
    (stopped / "offroad-3ag" / "manifest.json").unlink()
    with pytest.raises(SystemExit, match=r"offroad-3ag.*unfinished"):
        cli.main(["check-data", str(stopped)])
    copied = Path(shutil.copytree(split, tmp_path / "copied"))  # a world folder without a manifest copied in
    shutil.copytree(split / "offroad-3ag", copied / "extra")
    (copied / "extra" / "manifest.json").unlink()
    with pytest.raises(SystemExit, match=r"extra.*unfinished"):
        cli.main(["check-data", str(copied)])
    missing = Path(shutil.copytree(split, tmp_path / "missing"))  # stopped before its second world began
    shutil.rmtree(missing / "offroad-3ag")
    with pytest.raises(SystemExit, match=r"offroad-3ag.*not collected"):
        cli.main(["check-data", str(missing)])


@pytest.mark.parametrize("fault", ["shards dropped", "counts edited", "frames edited", "shard not listed"])
def test_manifest_counts_are_checked_against_shards_and_disk(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                             fault: str) -> None:
    data = Path(shutil.copytree(tiny_dataset(), tmp_path / "data"))  # 4 episodes in 2 shards
    manifest = json.loads((data / "manifest.json").read_text())
    if fault == "shards dropped":  # the last entry of `shards` removed, its .tar left on disk
        edit_manifest(data, shards=manifest["shards"][:1])
        pattern = r"episodes=4 .* shards list 2 .*|shard-00001\.tar .*not listed"
    elif fault == "counts edited":
        edit_manifest(data, episodes=600, frames=99999)
        pattern = r"episodes=600 .* shards list 4"
    elif fault == "frames edited":
        edit_manifest(data, frames=manifest["frames"] + 1)
        pattern = rf"frames={manifest['frames'] + 1} .* {manifest['frames']} frames"
    else:
        shutil.copy(data / "shard-00001.tar", data / "shard-00002.tar")
        pattern = r"shard-00002\.tar .*not listed"
    with pytest.raises(DataError, match=pattern):
        check_dataset(data)
