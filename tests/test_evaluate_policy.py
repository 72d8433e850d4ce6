"""``marl-vlcm evaluate-policy``: where it writes, what it records, and a train run's files it leaves alone."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from marl_vlcm import cli


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished two-iteration train run with its video, keeping the checkpoint of iteration 1 of 2."""
    run = tmp_path_factory.mktemp("evaluate-policy") / "train"
    cli.main(["train", "env=offroad-2ag", "critic=mlp", "seed=0", "total_frames=80", "frames_per_batch=40",
              "env.num_envs=2", "env.max_steps=10", "+env.overrides.map_size=24", "logger.wandb=false",
              "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
              "eval.episodes=1", "checkpoint_every=1", "keep_checkpoints=true", "precision=fp32", f"run_dir={run}"])
    assert (run / "eval.gif").exists() and (run / "checkpoints" / "frames_0000000040.pt").exists()
    return run


def test_default_run_dir_is_beside_each_checkpoint(trained: Path, tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)
    final, early = trained / "checkpoint.pt", trained / "checkpoints" / "frames_0000000040.pt"
    for checkpoint in (final, early):
        cli.main(["evaluate-policy", f"checkpoint={checkpoint}", "episodes=1", "video=false"])
    assert not (tmp_path / "runs").exists()  # nothing in the working directory
    for checkpoint in (final, early):
        written = json.loads((checkpoint.parent / "evaluate" / checkpoint.stem / "evaluation.json").read_text())
        assert written["checkpoint"]["path"] == str(checkpoint)  # one evaluation per checkpoint, none overwritten


def test_a_train_run_keeps_its_video(trained: Path, tmp_path: Path) -> None:
    import shutil

    run = Path(shutil.copytree(trained, tmp_path / "run"))
    video = (run / "eval.gif").read_bytes()
    cli.main(["evaluate-policy", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1", f"run_dir={run}"])
    assert (run / "eval.gif").read_bytes() == video  # train's video stays
    assert (run / "evaluation.gif").stat().st_size > 0 and (run / "evaluation.json").exists()


def test_evaluation_records_its_settings_and_an_unfinished_checkpoint(trained: Path, tmp_path: Path,
                                                                       capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "early"
    cli.main(["evaluate-policy", f"checkpoint={trained / 'checkpoints' / 'frames_0000000040.pt'}", "episodes=1",
              "seed=7", "deterministic=false", "video=false", f"run_dir={out}"])
    written = json.loads((out / "evaluation.json").read_text())
    assert (written["episodes"], written["seed"], written["deterministic"]) == (1, 7, False)
    assert {k: written["checkpoint"][k] for k in ("iteration", "frames", "total_frames", "finished")} == {
        "iteration": 1, "frames": 40, "total_frames": 80, "finished": False}
    printed = capsys.readouterr().out
    assert "warning:" in printed and "unfinished run (iteration 1 of 2 (40 of 80 frames))" in printed, printed
    cli.main(["evaluate-policy", f"checkpoint={trained / 'checkpoint.pt'}", "episodes=1", "video=false",
              f"run_dir={tmp_path / 'final'}"])
    assert json.loads((tmp_path / "final" / "evaluation.json").read_text())["checkpoint"]["finished"] is True
    assert "warning:" not in capsys.readouterr().out
