"""``marl-vlcm plot-sweep``: the runs it plots, the summaries it skips, and the checks made before it writes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from marl_vlcm import cli

from conftest import fails


def train_run(folder: Path, seed: int, value: float) -> None:
    """A finished train run as plot-sweep reads it: a summary with label and curve, and its config.yaml."""
    folder.mkdir(parents=True)
    curve = [{"frames": 40, "iteration": 1, "train/team_return": value},
             {"frames": 80, "iteration": 2, "train/team_return": value + 1}]
    (folder / "summary.json").write_text(json.dumps({"label": "offroad-2ag critic=mlp", "curve": curve}))
    (folder / "config.yaml").write_text(OmegaConf.to_yaml({"seed": seed, "run_dir": str(folder),
                                                           "env": {"name": "offroad-2ag"}}))


def pipeline_like(root: Path) -> Path:
    """A pipeline-shaped folder: two train runs under compare/, and a pretrain summary (no label, no curve)."""
    for seed in (0, 1):
        train_run(root / "compare" / "offroad-2ag" / "mlp" / f"seed{seed}", seed, float(seed))
    (root / "pretrain").mkdir(parents=True)
    (root / "pretrain" / "summary.json").write_text(json.dumps({"steps": 2, "history": [{"step": 1, "loss": 1.0}]}))
    return root


def test_summaries_without_a_curve_are_skipped_and_counted(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = pipeline_like(tmp_path / "pipeline")
    cli.main(["plot-sweep", f"root={root}"])
    assert (root / "sweep.png").stat().st_size > 0
    out = capsys.readouterr().out
    assert "skipped 1 summary.json without a learning curve" in out and "pretrain" in out, out


def test_a_root_with_only_other_summaries_holds_no_run(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = tmp_path / "pretrain-only"
    (root / "pretrain").mkdir(parents=True)
    (root / "pretrain" / "summary.json").write_text(json.dumps({"steps": 2}))
    fails(["plot-sweep", f"root={root}", f"run_dir={tmp_path / 'plot'}"], capsys,
          r"holds no run .*1 summary.json without a learning curve skipped")
    assert not (tmp_path / "plot").exists()


def test_bad_root_or_key_is_refused_before_anything_is_written(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    missing = tmp_path / "nowhere"
    fails(["plot-sweep", f"root={missing}"], capsys, rf"root='{missing}' does not exist")
    assert not missing.exists()  # no config.yaml, no folder
    root = pipeline_like(tmp_path / "pipeline")
    before = sorted(p.relative_to(root) for p in root.rglob("*"))
    fails(["plot-sweep", f"root={root}", "key=eval/nope"], capsys,
          r"key='eval/nope' is invalid: .*valid: train/team_return")
    assert sorted(p.relative_to(root) for p in root.rglob("*")) == before  # no config.yaml, no sweep.png


@pytest.mark.faults
def test_plot_sweep_leaves_out_stale_runs_and_splits_settings(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """over a compare folder, ``.stale*`` runs are not averaged in, runs on the same env with other
    settings (a terrain) are not merged, and a metric key no run logged is refused, naming the logged ones."""
    from marl_vlcm.experiments import plot_sweep

    def fake_run(folder: Path, terrain: int, gamma: float, value: float) -> None:
        folder.mkdir(parents=True)
        curve = [{"frames": 40, "iteration": 1, "train/team_return": value}]
        (folder / "summary.json").write_text(json.dumps({"label": "offroad-3ag critic=mlp", "curve": curve}))
        (folder / "config.yaml").write_text(OmegaConf.to_yaml({
            "seed": int(folder.name[4]), "run_dir": str(folder),
            "env": {"name": "offroad-3ag", "overrides": {"terrain_seed": terrain}}, "algorithm": {"gamma": gamma}}))

    root = tmp_path / "compare"
    for seed in (0, 1):
        fake_run(root / "t0" / "mlp" / f"seed{seed}", 0, 0.9, 1.0)
        fake_run(root / "t7" / "mlp" / f"seed{seed}", 7, 0.9, 5.0)
    fake_run(root / "t0" / "mlp" / "seed0.stale1", 0, 0.99, 100.0)
    groups = plot_sweep.sweep_groups(root)
    assert {label: sorted(p.relative_to(root).as_posix() for p in runs) for label, runs in groups.items()} == {
        "offroad-3ag critic=mlp env.overrides.terrain_seed=0": ["t0/mlp/seed0", "t0/mlp/seed1"],
        "offroad-3ag critic=mlp env.overrides.terrain_seed=7": ["t7/mlp/seed0", "t7/mlp/seed1"]}
    fails(["plot-sweep", f"root={root}", "key=eval/nope"], capsys,
          r"key='eval/nope' is invalid: .*valid: train/team_return")
    assert not (root / "sweep.png").exists()
    cli.main(["plot-sweep", f"root={root}"])
    assert (root / "sweep.png").stat().st_size > 0
