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
                       match="valid jobs: check-data, collect, compare, compare-tables, contrast-level, critic-grid, "
                             "critic-protocol, demo, evaluate-critic, evaluate-policy, keep-runs, language-report, "
                             "pipeline, plot-sweep, pretrain, pretrain-budget, pretrain-mlp, protocol-variants, "
                             "rware-curves, train"):
        cli.main(["dmeo"])


@pytest.mark.parametrize("job", ["critic-protocol", "pretrain-budget", "protocol-variants", "rware-curves",
                                 "language-report", "compare-tables", "contrast-level", "keep-runs"])
def test_research_jobs_show_their_typed_config(job: str, capsys: pytest.CaptureFixture) -> None:
    """Each research job of the experiments wing is a Hydra job: ``--cfg job`` prints its config, whose every
    field the config's docstring describes."""
    import dataclasses
    import importlib

    cli.main([job, "--cfg", "job"])
    shown = capsys.readouterr().out
    module = importlib.import_module(cli.JOBS[job])
    config = next(v for v in vars(module).values() if dataclasses.is_dataclass(v) and v.__module__ == module.__name__
                  and v.__name__.endswith("Config"))
    for f in dataclasses.fields(config):
        assert f"{f.name}:" in shown, f.name
        assert f.name in config.__doc__, f"{config.__name__}'s docstring does not describe {f.name}"
