"""The run-directory guard (:mod:`marl_vlcm.run_dir`): a split dataset's folder (its outputs live in its world
folders) and an ``evaluate-critic`` run folder are another job's outputs, refused by ``train`` and ``pretrain``
before anything is written."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.run_dir import check_run_dir, config_name, outputs_in

from conftest import COLLECT, LEVELS, PRETRAIN, TINY_SPLIT, TINY_TRAIN, TRAIN, copy_dataset, fails, tree

TRAIN_2AG = ["train", "env=offroad-2ag", "critic=mlp", "precision=fp32", *TINY_TRAIN]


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
    fails([*TRAIN_2AG, f"run_dir={data}"], capsys,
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
    fails([*TRAIN_2AG, f"run_dir={run}"], capsys,
          rf"run_dir={run} holds the outputs of a `marl-vlcm evaluate-critic` run "
          r"\(evaluation.json, predictions.csv, table.md\)")
    assert tree(run) == before
    check_run_dir("evaluate-critic", run)  # its own run: evaluated again in place
    assert config_name("evaluate-critic", run) == "config.yaml"
    assert config_name("evaluate-policy", run) == "evaluate-policy.config.yaml"  # the owner's config.yaml stays


@pytest.mark.faults
def test_rejected_command_keeps_the_runs_config(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = Path(shutil.copytree(trained, tmp_path / "finished"))
    before = (run_dir / "config.yaml").read_text()
    fails([*TRAIN, f"run_dir={run_dir}", "total_frames=-5"], capsys, "total_frames=-5 is invalid")
    assert (run_dir / "config.yaml").read_text() == before
    # 7. resume compares the saved config; resume without a checkpoint says so
    fails([*TRAIN, f"run_dir={run_dir}", "resume=true", "seed=1"], capsys,
          r"1 field\(s\) that must match: seed: 0 -> 1")
    fails([*TRAIN, f"run_dir={run_dir}", "resume=true", "env=offroad-5ag", "env.num_envs=4", "env.max_steps=10"],
          capsys, r"env.name: 'offroad-3ag' -> 'offroad-5ag'")
    assert (run_dir / "config.yaml").read_text() == before
    cli.main([*TRAIN, f"run_dir={run_dir}", "resume=true", "total_frames=160"])  # a longer run may resume
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 160
    fails([*TRAIN, f"run_dir={tmp_path / 'empty'}", "resume=true"], capsys,
          r"resume=true but .*empty.checkpoint\.pt does not exist")


@pytest.mark.faults
def test_jobs_refuse_another_jobs_outputs(dataset: Path, trained: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    data = copy_dataset(dataset, tmp_path / "data")
    run = Path(shutil.copytree(trained, tmp_path / "run"))
    data_before, run_before = tree(data), tree(run)
    fails([*TRAIN, f"run_dir={data}"], capsys,
          rf"run_dir={data} holds the outputs of a `marl-vlcm collect` run "
          r"\(collect.json, manifest.json, shard-\*.tar\)")
    fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run}"], capsys,
          r"holds the outputs of a `marl-vlcm train` run \(checkpoint.pt\)")
    fails([*COLLECT, f"out_dir={run}", "pilot_episodes=0", *LEVELS], capsys,
          r"holds the outputs of a `marl-vlcm train` run \(checkpoint.pt\)")
    fails(["compare", f"run_dir={data}", "critics=[mlp]", "seeds=[0]", "total_frames=80", "frames_per_batch=40",
           "env.num_envs=2", "env.max_steps=10", "eval_points=2"], capsys,
          r"holds the outputs of a `marl-vlcm collect` run")
    assert tree(data) == data_before and tree(run) == run_before
    # a job that does not own its folder (evaluation, plots) leaves the owner's config.yaml alone
    cli.main(["evaluate-policy", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1", "video=false", f"run_dir={run}"])
    assert (run / "config.yaml").read_bytes() == (trained / "config.yaml").read_bytes()
    assert OmegaConf.load(run / "evaluate-policy.config.yaml").episodes == 1
