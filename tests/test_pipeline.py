"""The main job on a tiny budget: every stage (collect, pretrain, evaluate-critic, compare, report) runs."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from marl_vlcm import cli

TINY = ["id_split=tiny-id", "ood_split=tiny-ood", "episodes=4", "test_episodes=4", "max_steps=12", "pretrain.steps=2",
        "pretrain.data.clip.horizon=4", "compare.total_frames=80", "compare.frames_per_batch=40",
        "compare.env.num_envs=2", "compare.env.max_steps=10", "compare.reference_episodes=4",
        "levels=[{name: random, kind: random}, {name: expert}]",
        "compare.tasks=[{name: offroad-2ag, env: offroad-2ag, split: id, overrides: {map_size: 24}}]"]


@pytest.mark.e2e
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
    from marl_vlcm.experiments.pipeline import PipelineConfig, run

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
    from marl_vlcm.experiments import pipeline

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
        cli.main(["pipeline", f"run_dir={tmp_path / 'p'}", "compare.total_frames=100", "compare.frames_per_batch=40",
                  "compare.env.num_envs=2"])
    assert "compare.total_frames=100 is invalid: it must be a multiple of compare.frames_per_batch = 40" in \
        capsys.readouterr().err
    assert not (tmp_path / "p").exists()


def test_a_setting_travels_from_the_pipeline_to_each_train_run_as_typed_fields(tmp_path: Path) -> None:
    """``pipeline compare.total_frames=... compare.env.num_envs=...`` is the ``CompareConfig`` the compare stage
    starts from (its config file, read back by Hydra), whose runs' ``TrainConfig`` carry the same values."""
    from marl_vlcm import configs
    from marl_vlcm.experiments.compare import train_config
    from marl_vlcm.experiments.pipeline import PipelineConfig, stage_configs

    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(PipelineConfig), OmegaConf.from_dotlist(
        ["compare.total_frames=480", "compare.frames_per_batch=48", "compare.env.num_envs=4", "pretrain.steps=7"])))
    stages = stage_configs(cfg, tmp_path)
    assert stages["pretrain"].steps == 7 and stages["pretrain"].data.train == [str(tmp_path / "data" / "train")]
    compare = stages["compare"]
    path = configs.write(tmp_path / "compare" / "config.yaml", "compare", compare, {})
    read = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(type(compare)),
                                               {k: v for k, v in OmegaConf.load(path).items() if k != "defaults"}))
    assert read == compare
    train, _ = train_config(read, read.tasks[1], "vlcm-frozen", 0, tmp_path / "run")
    assert (train.total_frames, train.frames_per_batch, train.env.num_envs, train.env.max_steps) == (480, 48, 4, 100)
    assert train.critic.checkpoint == str(tmp_path / "pretrain" / "checkpoint") and train.critic.mode == "frozen"
