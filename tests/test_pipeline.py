"""The main job on a tiny budget: every stage (collect, pretrain, evaluate-critic, compare, report) runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from marl_vlcm import cli

TINY = ["id_split=tiny-id", "ood_split=tiny-ood", "episodes=4", "test_episodes=4", "max_steps=12", "pretrain_steps=2",
        "horizon=4", "mappo_frames=80", "frames_per_batch=40", "num_envs=2", "mappo_max_steps=10",
        "levels=[{name: random, kind: random}, {name: expert}]",
        "tasks=[{name: offroad-2ag, env: offroad-2ag, split: id, overrides: {map_size: 24}}]"]


def test_pipeline_runs_every_stage(tmp_path: Path) -> None:
    root = tmp_path / "pipeline"
    cli.main(["pipeline", f"run_dir={root}", *TINY])
    report = (root / "report.md").read_text()
    for heading in ("## 1. Dataset", "## 2. MA-VLCM value estimation", "## 3. MAPPO with each critic", "| ID | offroad |",
                    "vlcm-frozen", "## Who won"):
        assert heading in report, heading
    assert set(json.loads((root / "timings.json").read_text())) == {"collect", "pretrain", "evaluate", "compare", "report"}
    assert (root / "compare" / "offroad-2ag.png").exists() and (root / "evaluation" / "values.png").exists()
    results = json.loads((root / "compare" / "results.json").read_text())
    assert set(results["tasks"]["offroad-2ag"]["critics"]) == {"mlp", "vlcm-frozen"}
    # a stage alone, rerun on the finished outputs: the comparison reuses its runs
    cli.main(["pipeline", f"run_dir={root}", "stages=[compare, report]", *TINY])


def test_unknown_stage_is_refused(tmp_path: Path) -> None:
    from marl_vlcm.jobs.pipeline import PipelineConfig, run

    with pytest.raises(ValueError, match=r"stages \['train'\] are invalid; valid: collect, pretrain"):
        run(PipelineConfig(run_dir=str(tmp_path), stages=["train"]))
