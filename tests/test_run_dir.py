"""The run-directory guard (:mod:`marl_vlcm.run_dir`): a split dataset's folder (its outputs live in its world
folders) and an ``evaluate-critic`` run folder are another job's outputs, refused by ``train`` and ``pretrain``
before anything is written."""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest

from marl_vlcm.run_dir import check_run_dir, config_name, outputs_in

from conftest import TINY_SPLIT, TINY_TRAIN, fails

TRAIN = ["train", "env=offroad-2ag", "critic=mlp", "precision=fp32", *TINY_TRAIN]


def tree(directory: Path) -> dict[str, str]:
    """sha256 of every file under ``directory``."""
    return {str(p.relative_to(directory)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(directory.rglob("*")) if p.is_file()}


def evaluate_critic_folder(directory: Path) -> Path:
    """The files an ``evaluate-critic`` run leaves in its ``run_dir``."""
    directory.mkdir(parents=True)
    (directory / "config.yaml").write_text("checkpoint: some/checkpoint\n")
    (directory / "evaluation.json").write_text(json.dumps({"splits": {}}))
    (directory / "predictions.csv").write_text("split,world,truth,pred,lower,upper,episode\n")
    (directory / "table.md").write_text("| split |\n")
    return directory


def test_train_and_pretrain_refuse_a_split_dataset_folder(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                          capsys: pytest.CaptureFixture) -> None:
    data = Path(shutil.copytree(tiny_dataset("offroad-2ag", *TINY_SPLIT), tmp_path / "data"))
    before = tree(data)
    found = outputs_in(data)["collect"]
    assert {"offroad-2ag/manifest.json", "offroad-3ag/collect.json", "offroad-3ag/shard-*.tar"} <= set(found)
    fails([*TRAIN, f"run_dir={data}"], capsys,
          rf"run_dir={data} holds the outputs of a `marl-vlcm collect` run \(.*offroad-2ag/manifest.json")
    fails(["pretrain", f"data.train=[{data}]", f"run_dir={data}", "steps=1", "logger.wandb=false"], capsys,
          rf"run_dir={data} holds the outputs of a `marl-vlcm collect` run")
    assert tree(data) == before  # config.yaml and overrides.yaml included; no checkpoint beside the worlds
    (data / "offroad-3ag" / "manifest.json").unlink()  # a world still collecting is the collection's too
    with pytest.raises(ValueError, match=r"offroad-3ag/collect.json"):
        check_run_dir("train", data)


def test_train_refuses_an_evaluate_critic_folder(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run = evaluate_critic_folder(tmp_path / "evaluation")
    before = tree(run)
    fails([*TRAIN, f"run_dir={run}"], capsys,
          rf"run_dir={run} holds the outputs of a `marl-vlcm evaluate-critic` run "
          r"\(evaluation.json, predictions.csv, table.md\)")
    assert tree(run) == before
    check_run_dir("evaluate-critic", run)  # its own run: evaluated again in place
    assert config_name("evaluate-critic", run) == "config.yaml"
    assert config_name("evaluate-policy", run) == "evaluate-policy.config.yaml"  # the owner's config.yaml stays
