"""MA-VLCM pretraining (:mod:`marl_vlcm.critics.vlcm.trainer`) under faults: corrupt frames, divergence, NaN at
any step, kills at a checkpoint write, and a resume on other data."""

from __future__ import annotations

import json
import re
import shutil
from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli

from conftest import (
    PRETRAIN,
    assert_equal_tensors,
    collect_dataset,
    copy_dataset,
    critic_tensors,
    digest,
    driver,
    fails,
    flip,
    tree,
)


@pytest.mark.faults
def test_pretrain_skips_a_corrupt_frame(dataset: Path, tmp_path: Path) -> None:
    """The issue's reproduction: 8 flipped bytes in a frame, ``pretrain ... data.clip.on_error=skip``."""
    bad = copy_dataset(dataset, tmp_path / "bad")
    flip(bad / "shard-00000.tar", "frames.pngs", sample=0)
    run_dir = tmp_path / "run"
    cli.main([*PRETRAIN, f"data.train=[{bad}]", f"data.calibration=[{bad}]", "data.clip.on_error=skip",
              f"run_dir={run_dir}", "steps=2", "checkpoint_every=2"])
    history = json.loads((run_dir / "summary.json").read_text())["history"]
    assert max(h["data/skipped_samples"] for h in history) == 1


@pytest.mark.faults
def test_pretrain_divergence_keeps_a_good_checkpoint(dataset: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    run_dir = tmp_path / "diverged"
    fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}", "lr=1e30", "warmup_steps=0", "steps=4"],
          capsys, "FloatingPointError: non-finite")
    if (run_dir / "trainer_state.pt").exists():  # whatever was saved is finite and trains on finitely
        args = [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}", "lr=1e30", "warmup_steps=0", "steps=4",
                "resume=true"]
        from hydra import compose, initialize_config_dir

        from marl_vlcm.jobs import pretrain

        pretrain.register_configs()
        with initialize_config_dir(config_dir=str(cli.PRESETS), version_base="1.3"):
            cfg = OmegaConf.to_object(compose("pretrain", overrides=args[1:]))
        trainer = VlcmTrainer(cfg)
        params = torch.cat([p.detach().flatten() for p in trainer.params])
        assert torch.isfinite(params).all()
        loss, _ = trainer.loss(next(trainer.micro_batches(trainer.step)))
        assert torch.isfinite(loss)


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", [2, 3, 4, 5])  # config.yaml, then (trainer_state, critic) per step
def test_pretrain_killed_at_a_checkpoint_write_resumes_to_equal_parameters(dataset: Path, pretrain_reference: Path,
                                                                            tmp_path: Path, mode: str, n: int) -> None:
    run_dir = tmp_path / "killed"
    job = [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"]
    driver(mode, str(n), *job)
    final = driver("none", "0", *job, f"resume={str((run_dir / 'trainer_state.pt').exists()).lower()}")
    assert final.returncode == 0, final.stderr[-2000:]
    assert_equal_tensors(critic_tensors(run_dir), critic_tensors(pretrain_reference))
    assert not [p for p in run_dir.iterdir() if ".tmp" in p.name or ".old" in p.name]


@pytest.mark.faults
@pytest.mark.slow
@pytest.mark.parametrize("at", [1, 2])
def test_pretrain_nan_at_any_step_keeps_the_last_good_checkpoint(dataset: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch, at: int) -> None:
    """Parameters poisoned after step ``at``: the run stops, and the checkpoint on disk is the last good one."""
    from marl_vlcm.checkpoint import non_finite_tensors
    from marl_vlcm.critics.vlcm import trainer as trainer_module

    run_dir = tmp_path / "nan"
    original = trainer_module.VlcmTrainer.save

    def poisoned_save(self, stream=None):
        if self.step == at:
            with torch.no_grad():
                self.params[0].fill_(float("nan"))
        return original(self, stream)

    monkeypatch.setattr(trainer_module.VlcmTrainer, "save", poisoned_save)
    with pytest.raises(SystemExit):
        cli.main([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"])
    if at == 1:
        assert not (run_dir / "trainer_state.pt").exists() and not (run_dir / "checkpoint").exists()
    else:
        state = torch.load(run_dir / "trainer_state.pt", weights_only=True)
        assert state["step"] == at - 1 and not non_finite_tensors(state["model"])
        assert not non_finite_tensors(critic_tensors(run_dir))


@pytest.mark.faults
def test_pretrain_resume_refuses_other_data_and_a_rerun_keeps_the_run(dataset: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    from marl_vlcm.critics.checkpoint import read_card

    data = copy_dataset(dataset, tmp_path / "data")
    old = digest(data / "manifest.json")
    run_dir = tmp_path / "pretrained"
    job = [*PRETRAIN, f"data.train=[{data}]", f"run_dir={run_dir}", "steps=1"]
    cli.main(job)
    card = read_card(run_dir / "checkpoint")
    assert card["data"]["manifest_sha256"] == {str(data): old}  # the model card names the data it was trained on
    assert old in (run_dir / "checkpoint" / "README.md").read_text()
    shutil.rmtree(data)
    collect_dataset(data, "seed=1")  # other episodes at the same path
    new = digest(data / "manifest.json")
    assert new != old
    before = tree(run_dir)
    fails([*job, "steps=2", "resume=true"], capsys,
          rf"training data differs from the data .* was trained on: {re.escape(str(data))}: manifest sha256 {old} at "
          rf"the start, {new} now")
    # a finished pretraining is not replaced without overwrite=true either
    fails(job, capsys, r"holds a finished `marl-vlcm pretrain` run \(summary.json, trainer_state.pt\)")
    assert tree(run_dir) == before
    cli.main([*job, "overwrite=true"])
    assert read_card(run_dir / "checkpoint")["data"]["manifest_sha256"] == {str(data): new}
