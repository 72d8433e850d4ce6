"""Smoke tests of the ``marl-vlcm`` console command, one per job, with a tiny budget."""

from __future__ import annotations

from pathlib import Path

import imageio.v3 as iio
import pytest

from marl_vlcm import cli


def test_demo_writes_videos_and_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "demo"
    cli.main(["demo", "max_steps=8", "resolution=64", f"run_dir={out}"])
    for world in ("rware-tiny-2ag", "offroad-3ag"):
        video = iio.imread(out / f"{world}.gif")
        assert video.shape[0] == 9 and video.shape[1:3] == (64, 64)
    assert (out / "config.yaml").exists()
    assert (out / "overrides.yaml").read_text().splitlines() == ["- max_steps=8", "- resolution=64", f"- run_dir={out}"]
    assert "team return" in capsys.readouterr().out


def test_unknown_job_lists_valid_ones() -> None:
    with pytest.raises(SystemExit,
                       match="valid jobs: check-data, collect, compare, critic-grid, demo, evaluate-critic, "
                             "evaluate-policy, pipeline, plot-sweep, pretrain, pretrain-mlp, train"):
        cli.main(["dmeo"])
