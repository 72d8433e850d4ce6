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
    for heading in ("## 1. Dataset", "## 2. MA-VLCM value estimation", "## 3. MAPPO with each critic",
                    "| ID | offroad |",
                    "vlcm-frozen", "## Who won"):
        assert heading in report, heading
    assert "| set | world | episodes | random | expert |" in report  # one row per set and world, levels as columns
    assert "| train | offroad-2ag | 4 |" in report
    page = (root / "report.html").read_text()
    assert page.count("<img src=\"data:image/png;base64,") >= 3 and "<table>" in page  # plots embedded
    assert (root / "compare" / "report.html").exists()
    stages = {"collect", "pretrain", "evaluate", "compare", "report"}
    assert set(json.loads((root / "timings.json").read_text())) == stages
    assert (root / "compare" / "offroad-2ag.png").exists() and (root / "evaluation" / "values.png").exists()
    results = json.loads((root / "compare" / "results.json").read_text())
    assert set(results["tasks"]["offroad-2ag"]["critics"]) == {"mlp", "vlcm-frozen"}
    # a stage alone, rerun on the finished outputs: the comparison reuses its runs
    cli.main(["pipeline", f"run_dir={root}", "stages=[compare, report]", *TINY])


def test_unknown_stage_is_refused(tmp_path: Path) -> None:
    from marl_vlcm.jobs.pipeline import PipelineConfig, run

    with pytest.raises(ValueError, match=r"stages \['train'\] are invalid; valid: collect, pretrain"):
        run(PipelineConfig(run_dir=str(tmp_path), stages=["train"]))


@pytest.mark.slow
def test_report_renders_in_headless_chromium(tmp_path: Path) -> None:
    """The pipeline's HTML report in a real browser (Debian's ``chromium``): a screenshot of it is saved as
    ``benchmarks/results/report_screenshot.png``."""
    import shutil
    import subprocess

    import imageio.v3 as iio

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("no chromium (apt-get install -y chromium)")
    root = tmp_path / "pipeline"
    cli.main(["pipeline", f"run_dir={root}", *TINY])
    shot = tmp_path / "report.png"
    subprocess.run([browser, "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                    "--disable-background-networking", "--disable-component-update", "--disable-sync",
                    f"--user-data-dir={tmp_path / 'profile'}", "--hide-scrollbars", "--window-size=1200,2600",
                    f"--screenshot={shot}", (root / "report.html").as_uri()], check=True, timeout=120,
                   capture_output=True)
    image = iio.imread(shot)
    assert image.shape[:2] == (2600, 1200)
    assert (image[..., :3] < 200).any(axis=-1).mean() > 0.02  # text, tables and plots, not a blank page
    results = Path(__file__).resolve().parents[1] / "benchmarks" / "results"
    shutil.copy(shot, results / "report_screenshot.png")


def test_report_has_the_stage_timings_and_a_stage_alone_keeps_the_others(tmp_path: Path,
                                                                          monkeypatch: pytest.MonkeyPatch) -> None:
    """The report stage reads the timings of the stages before it; ``stages=[report]`` later replaces the
    report's own row of ``timings.json`` and keeps the others'."""
    from marl_vlcm.jobs import pipeline

    ran: list[str] = []
    monkeypatch.setattr(pipeline, "marl_vlcm", lambda log, job, *args: ran.append(job))  # no subprocesses
    root = tmp_path / "pipeline"
    root.mkdir()  # as the CLI makes it
    pipeline.run(pipeline.PipelineConfig(run_dir=str(root), stages=["collect", "evaluate", "report"]))
    assert ran == ["collect"] * 4 + ["evaluate-critic"]
    report = (root / "report.md").read_text()
    assert "## Stage timings" in report and "| collect |" in report and "| evaluate |" in report, report
    first = json.loads((root / "timings.json").read_text())
    assert list(first) == ["collect", "evaluate", "report"]
    pipeline.run(pipeline.PipelineConfig(run_dir=str(root), stages=["report"]))
    again = json.loads((root / "timings.json").read_text())
    assert list(again) == ["collect", "evaluate", "report"]
    assert {k: again[k] for k in ("collect", "evaluate")} == {k: first[k] for k in ("collect", "evaluate")}
    assert "| collect |" in (root / "report.md").read_text()


def test_a_mappo_budget_that_would_be_cut_is_refused_before_any_stage(tmp_path: Path, capsys) -> None:
    with pytest.raises(SystemExit):
        cli.main(["pipeline", f"run_dir={tmp_path / 'p'}", "mappo_frames=100", "frames_per_batch=40", "num_envs=2"])
    assert "mappo_frames=100 is invalid: it must be a multiple of frames_per_batch = 40" in capsys.readouterr().err
    assert not (tmp_path / "p").exists()
