"""``marl-vlcm compare``: the protocol's defaults, a tiny end-to-end comparison (2 tasks x 2 critics x 3 seeds)
with its report and JSON, and run-by-run reuse (same arguments, code and checkpoints) or rerun (changed)."""

from __future__ import annotations

import json
import shutil
import sys
from dataclasses import asdict
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained
from marl_vlcm.experiments import compare, grid
from marl_vlcm.experiments.compare import CompareConfig, CompareTask, runs
from marl_vlcm.experiments.compare import config as compare_config
from marl_vlcm.experiments.compare.config import CompareEnv

from conftest import fails, in_process


def test_defaults_are_the_protocol() -> None:
    cfg = CompareConfig(checkpoint="vlcm", mlp_checkpoint="mlp")
    tasks = {t.name: t for t in cfg.tasks}
    assert set(tasks) == {"offroad-3ag-t0", "offroad-3ag-t7", "offroad-5ag-t7", "offroad-3ag-t7-keep-out-north",
                          "offroad-3ag-t7-keep-out-west", "rware-tiny-2ag", "rware-tiny-4ag"}
    assert tasks["offroad-5ag-t7"].env == "offroad-5ag" and tasks["offroad-3ag-t7-keep-out-west"].overrides == {
        "terrain_seed": 7, "planner_hint": False, "constraint": "keep_out_west"}
    assert all(t.overrides["planner_hint"] is False for t in cfg.tasks if t.env.startswith("offroad"))
    assert [t.split for t in cfg.tasks].count("id") == 2
    assert compare.task_seeds(cfg, tasks["offroad-3ag-t0"]) == [0, 1, 2, 3, 4]
    assert compare.task_seeds(cfg, tasks["rware-tiny-4ag"]) == [0, 1, 2]
    assert compare.frames(cfg, tasks["offroad-3ag-t7"]) >= 1_200_000
    assert compare.frames(cfg, tasks["rware-tiny-2ag"]) == 4_992_000  # 312 batches of 16,000
    assert cfg.critics == list(compare.CRITICS)
    assert compare.task_critics(cfg, tasks["rware-tiny-4ag"]) == ["mlp", "mlp-pretrained", "vlcm-head"]
    (mlp, choices), (vlcm, _) = (compare.train_config(cfg, tasks["offroad-3ag-t0"], c, 0, Path("r"))
                                 for c in ("mlp", "vlcm-lora"))
    assert choices == {"env": "offroad-3ag", "critic": "mlp"}
    assert mlp.critic.hidden == [128, 128] and mlp.critic.lr == 1e-3  # the preset's critic keys: the MLP's only
    assert (vlcm.critic.checkpoint, vlcm.critic.mode, vlcm.critic.lora_layers, vlcm.critic.lr) == ("vlcm", "lora", 1,
                                                                                                  1e-4)
    assert mlp.algorithm.value_norm and not vlcm.algorithm.value_norm
    shared = lambda c: {k: v for k, v in asdict(c).items() if k not in ("critic", "algorithm")}  # noqa: E731
    assert shared(mlp) == shared(vlcm)  # the same frames and hyperparameters but the critic's own
    assert asdict(mlp.algorithm) == {**asdict(vlcm.algorithm), "value_norm": True}
    assert (mlp.env.num_envs, mlp.total_frames, mlp.eval.every_frames) == (128, 1_228_800, 76_800)
    assert mlp.env.overrides == {"terrain_seed": 0, "planner_hint": False}
    pretrained, _ = compare.train_config(cfg, tasks["rware-tiny-2ag"], "mlp-pretrained", 1, Path("r"))
    assert (pretrained.critic.checkpoint, pretrained.total_frames, pretrained.env.num_envs) == ("mlp", 4_992_000, 32)


@pytest.mark.parametrize("critic", list(compare.CRITICS))
@pytest.mark.parametrize("task", ["offroad-5ag-t7", "rware-tiny-4ag"])
def test_every_protocol_run_starts_train_from_its_config_file(task: str, critic: str, tmp_path: Path,
                                                              capsys) -> None:
    """Each run's config, written once as a file, is what ``marl-vlcm train`` reads back: the same config."""
    from marl_vlcm import configs
    from marl_vlcm.jobs import train

    cfg = CompareConfig(checkpoint="vlcm", mlp_checkpoint="mlp")
    config, choices = compare.train_config(cfg, next(t for t in cfg.tasks if t.name == task), critic, 0,
                                           tmp_path / "run")
    path = configs.write(tmp_path / "run" / "config.yaml", "train", config, choices)
    read = {}
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(train, "validate", lambda c: read.setdefault("config", c))
        patch.setattr(train, "run", lambda c: None)
        cli.main(["train", *configs.start_flags(path)])
    assert read["config"] == config and type(read["config"].critic) is type(config.critic)


def test_bad_settings_are_refused_before_any_run() -> None:
    with pytest.raises(ValueError, match=r"critics \['nope'\] are invalid; valid: mlp, mlp-obs, mlp-pretrained"):
        compare.validate(CompareConfig(critics=["nope"]))
    with pytest.raises(ValueError, match="mlp-pretrained needs mlp_checkpoint="):
        compare.validate(CompareConfig(critics=["mlp-pretrained"]))
    with pytest.raises(ValueError, match="needs eval_episodes > 0"):
        compare.validate(CompareConfig(critics=["mlp"], eval_episodes=0))


def mlp_checkpoint(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    return save_pretrained(path, ObservationValueNet(cfg), cfg, {"note": "untrained, for the smoke test"})


def tiny(root: Path, checkpoint: Path, **kw) -> CompareConfig:
    tasks = [CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24}),
             CompareTask("rware-tiny-2ag", "rware-tiny-2ag", "ood")]
    settings = dict(run_dir=str(root), mlp_checkpoint=str(checkpoint), tasks=tasks,
                    critics=["mlp", "mlp-obs", "mlp-pretrained"],
                    seeds=[0, 1, 2], total_frames=80, frames_per_batch=40, env=CompareEnv(num_envs=2, max_steps=10),
                    eval_episodes=2,
                    eval_points=2, reference_episodes=1, bootstrap_resamples=100,
                    train_overrides=["algorithm.minibatches=2", "algorithm.epochs=1", "actor.hidden=[16]"])
    return CompareConfig(**{**settings, **kw})


@pytest.fixture(scope="module")
def smoke(tmp_path_factory: pytest.TempPathFactory):
    root = tmp_path_factory.mktemp("compare")
    checkpoint = mlp_checkpoint(root / "mlp-checkpoint", 0)
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        results = compare.run(tiny(root / "run", checkpoint))
    return root, checkpoint, results


@pytest.mark.e2e
def test_smoke_writes_report_html_and_json(smoke) -> None:
    root, _, results = smoke
    run = root / "run"
    assert set(results["tasks"]) == {"offroad-2ag", "rware-tiny-2ag"}
    offroad = results["tasks"]["offroad-2ag"]
    assert set(offroad["critics"]) == {"mlp", "mlp-obs", "mlp-pretrained"}
    assert offroad["references"]["expert"] is not None
    # the paired contrasts whose critics ran, Holm-corrected over both tasks' figures
    assert set(offroad["contrasts"]) == {"pretraining", "best against mlp"} and results["contrast_family"] == 8
    pretraining = offroad["contrasts"]["pretraining"]
    assert (pretraining["a"], pretraining["b"], pretraining["seeds"]) == ("mlp-pretrained", "mlp-obs", [0, 1, 2])
    assert pretraining["final"]["p_holm"] >= pretraining["final"]["p_value"] and "declared" in pretraining["auc"]
    assert offroad["contrasts"]["best against mlp"]["a"] in ("mlp-obs", "mlp-pretrained")
    assert offroad["critics"]["mlp"]["frames_to_90_censored"]["seeds"] == 3
    assert len(offroad["critics"]["mlp"]["final_sampled"]) == 3  # eval.sampled: the sampled policy's return
    assert all(np.isfinite(offroad["critics"]["mlp"]["final_sampled"]))
    entry = offroad["critics"]["mlp"]
    assert len(entry["final"]) == 3 and {"value", "low", "high"} <= set(entry["final_ci"])
    assert set(entry["value_quality"]) == {"train/value_ev_mc", "train/value_spearman_mc"}
    assert offroad["verdict"]["kind"] in ("winner", "tie", "nobody")
    saved = json.loads((run / "results.json").read_text())
    assert saved["code"]["source_sha256"] and saved["code"]["git"] and "offroad" in saved["aggregate"]
    assert saved["checkpoints"]["mlp_checkpoint"][0]["mappo_seeds"] == [0, 1, 2]
    report = (run / "report.md").read_text()
    for text in ("## Who won", "## Across tasks (rliable)", "## Contrasts (paired over seeds)", "reach it)",
                 "optimality gap final", "| final return (sampled policy) | AUC |",
                 "Spearman (MC)", "Pretrained critics (MAPPO seed k", "| MLP | `",
                 "**offroad-2ag** (ID)", "**rware-tiny-2ag** (OOD)"):
        assert text in report, text
    # RWARE in 80 frames: nothing learns, and the report says so rather than naming a winner
    assert results["tasks"]["rware-tiny-2ag"]["verdict"]["kind"] == "nobody"
    page = (run / "report.html").read_text()
    assert page.count('<img src="data:image/png;base64,') >= 3 and "<table>" in page  # self-contained
    assert (run / "offroad-2ag.png").is_file() and (run / "profiles_offroad.png").is_file()


@pytest.mark.e2e
def test_report_only_reports_the_finished_runs_and_lists_the_rest(smoke) -> None:
    root, checkpoint, _ = smoke
    run = root / "report-only"
    shutil.copytree(root / "run", run)
    one = dict(tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], critics=["mlp"])
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", lambda *a: pytest.fail("report_only ran a job"))
        results = compare.run(tiny(run, checkpoint, seeds=[0, 1, 2, 7], report_only=True, **one))
        assert results["pending_runs"] == ["offroad-2ag/mlp/seed7"]
        assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["seeds"] == [0, 1, 2]
        report = (run / "report.md").read_text()
        assert "**Partial grid**: 1 runs not finished yet" in report and "| offroad-2ag | 3 / 4 |" in report
        # a critic with fewer than 3 runs on a task waits outside the aggregates; the others are aggregated
        shutil.rmtree(run / "offroad-2ag" / "mlp-pretrained" / "seed2")
        both = compare.run(tiny(run, checkpoint, seeds=[0, 1, 2], report_only=True,
                                tasks=one["tasks"], critics=["mlp", "mlp-pretrained"]))
        assert both["aggregate"]["offroad"]["critics"] == ["mlp"]
        assert "Not yet here (3 runs on every task needed): mlp-pretrained." in (run / "report.md").read_text()
        # a task that leaves a critic out of its own grid neither waits for it nor states a contrast over it
        task = CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24}, critics=["mlp", "mlp-obs"])
        own = compare.run(tiny(run, checkpoint, seeds=[0, 1, 2], report_only=True, tasks=[task]))
        assert set(own["tasks"]["offroad-2ag"]["contrasts"]) == {"best against mlp"}
        assert own["aggregate"]["offroad"]["critics"] == ["mlp", "mlp-obs"]
        assert "Not yet here" not in (run / "report.md").read_text()
        with pytest.raises(SystemExit, match="no run of this grid is finished"):
            compare.run(tiny(run, checkpoint, seeds=[7], report_only=True, **one))


@pytest.mark.e2e
def test_finished_runs_are_reused_and_changed_ones_rerun(smoke) -> None:
    root, checkpoint, _ = smoke
    run = root / "run"
    one = dict(tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], seeds=[0])
    summary = run / "offroad-2ag" / "mlp" / "seed0" / "summary.json"
    before = summary.stat().st_mtime_ns
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        compare.run(tiny(run, checkpoint, critics=["mlp"], **one))
        assert summary.stat().st_mtime_ns == before  # same arguments, code, checkpoints: reused
        log = (run / "compare.log").read_text()
        assert f"reuse {summary.parent}" in log
        tiny_overrides = tiny(run, checkpoint).train_overrides
        compare.run(tiny(run, checkpoint, critics=["mlp"], train_overrides=[*tiny_overrides, "algorithm.epochs=2"],
                         **one))
        assert (summary.stat().st_mtime_ns != before
                and (summary.parent.parent / "seed0.stale1" / "summary.json").is_file())
        assert "config changed in algorithm.epochs (1 -> 2)" in (run / "compare.log").read_text()
        # the pretrained critic's checkpoint changes: its run is rerun, and the log says why
        mlp_checkpoint(checkpoint, 1)
        compare.run(tiny(run, checkpoint, critics=["mlp-pretrained"], **one))
        assert "checkpoints changed in mlp (" in (run / "compare.log").read_text()


@pytest.mark.e2e
def test_a_run_of_other_code_is_reused_when_its_first_iteration_replays_exactly(smoke) -> None:
    root, checkpoint, _ = smoke
    run = root / "replay"
    shutil.copytree(root / "run", run)
    one = dict(tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], seeds=[1], critics=["mlp"])
    run_dir = run / "offroad-2ag" / "mlp" / "seed1"
    saved, summary = run_dir / "compare_run.json", run_dir / "summary.json"

    code_json = run_dir / "code.json"

    def made_by_other_code() -> None:  # the train module it ran is no module of this code
        code = json.loads(code_json.read_text())
        code_json.write_text(json.dumps({**code, "modules": {**code["modules"], "marl_vlcm.jobs.train": "0" * 64}}))

    made_by_other_code()
    before = summary.stat().st_mtime_ns
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        # a report reports it as it is, saying that other code made it
        results = compare.run(tiny(run, checkpoint, report_only=True, replay=True, **one))
        assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["final"]
        assert (f"report {run_dir}: finished with the same record, made by other code (train: marl_vlcm.jobs.train)"
                in (run / "compare.log").read_text())
        compare.run(tiny(run, checkpoint, replay=True, **one))
        assert summary.stat().st_mtime_ns == before  # reused, not rerun
        code = json.loads(code_json.read_text())
        assert grid.code_differences(grid_run_of(run_dir)) == [] and "replayed" not in json.loads(saved.read_text())
        assert code["replayed"][0]["changed"] == {"marl_vlcm.jobs.train": "0" * 64}
        assert "which this code's replay reproduces" in (run / "compare.log").read_text()
        assert not list(run_dir.parent.glob("replay-*"))  # the replay's directory is gone
        # a run whose first iteration this code does not reproduce is rerun
        made_by_other_code()
        finished = json.loads(summary.read_text())
        finished["curve"][0]["train/loss_critic"] += 1.0
        summary.write_text(json.dumps(finished))
        compare.run(tiny(run, checkpoint, replay=True, **one))
        assert (run_dir.parent / "seed1.stale1" / "summary.json").is_file()
        assert "its replay differs in train/loss_critic" in (run / "compare.log").read_text()


def grid_run_of(run_dir: Path) -> grid.GridRun:
    """A grid run of the finished compare run in ``run_dir`` (its train step, for its code record)."""
    return grid.GridRun(run_dir.name, run_dir, [grid.Step("train", [], run_dir / "summary.json",
                                                          run_dir / "train.log")])


def test_a_failed_run_starts_no_other(tmp_path: Path) -> None:
    started = []

    def failing(job, args, log, threads=None, echo=False, **_):
        started.append(args)
        raise RuntimeError("marl-vlcm train failed")

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", failing)
        with pytest.raises(RuntimeError, match="train failed"):
            compare.run(tiny(tmp_path / "run", mlp_checkpoint(tmp_path / "mlp", 0)))
    assert len(started) == 1  # of 12 runs, one at a time: the failed one only


OFFROAD_MLP = dict(tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], critics=["mlp"])


@pytest.fixture(scope="module")
def alone(tmp_path_factory: pytest.TempPathFactory, smoke) -> Path:
    """The offroad-2ag MLP cell of the tiny grid, seeds 0-2, each run in its own process (no other test
    reruns it, unlike the smoke grid's)."""
    root = tmp_path_factory.mktemp("alone") / "run"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        compare.run(tiny(root, smoke[1], **OFFROAD_MLP))
    return root


def same_first_iteration(run: Path, alone: Path, seed: int) -> None:
    mine, theirs = (json.loads((r / "offroad-2ag" / "mlp" / f"seed{seed}" / "summary.json").read_text())
                    for r in (run, alone))
    for key in ("train/loss_critic", "train/loss_objective", "train/team_return"):
        assert mine["curve"][0][key] == pytest.approx(theirs["curve"][0][key], rel=1e-5, abs=1e-7), key


@pytest.mark.e2e
def test_seeds_of_a_cell_train_in_one_process_each_reused_and_resumed_as_its_own_run(smoke, alone, tmp_path) -> None:
    """``seeds_per_process=3``: a cell's three seeds train in one ``train seeds=[0,1,2]`` process, each the run
    the grid trains alone (to 1e-5); a finished seed is reused, and two whose summaries are gone resume
    together from their checkpoints; a bad count is refused."""
    checkpoint = smoke[1]
    calls = []

    def recorded(job, args, log, threads=None, echo=False, **_):
        calls.append(args)
        in_process(job, args, log)

    one = dict(OFFROAD_MLP, seeds_per_process=3)
    run = tmp_path / "run"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", recorded)
        compare.run(tiny(run, checkpoint, **one))
        assert len(calls) == 1 and "seeds=[0,1,2]" in calls[0] and "resume=true" not in calls[0]
        for seed in range(3):
            same_first_iteration(run, alone, seed)
        compare.run(tiny(run, checkpoint, **one))
        assert len(calls) == 1  # every seed finished: reused
        for seed in (1, 2):
            (run / "offroad-2ag" / "mlp" / f"seed{seed}" / "summary.json").unlink()
        compare.run(tiny(run, checkpoint, **one))
        assert len(calls) == 2 and "seeds=[1,2]" in calls[1] and "resume=true" in calls[1]
    with pytest.raises(ValueError, match="seeds_per_process=0 is invalid"):
        compare.validate(CompareConfig(critics=["mlp"], seeds_per_process=0))


@pytest.mark.e2e
def test_a_grid_started_on_submitit_continues_on_ray_then_locally(smoke, alone, tmp_path) -> None:
    """Seed 0 trained as a job of submitit's local executor, seed 1 added as a task of a local Ray instance
    (seed 0 reused), then the local launcher reuses both; each seed is the run of the local launcher."""
    pytest.importorskip("submitit")
    ray = pytest.importorskip("ray")
    checkpoint, one = smoke[1], OFFROAD_MLP
    run = tmp_path / "run"
    compare.run(tiny(run, checkpoint, seeds=[0], launcher="submitit",
                     launcher_options={"cluster": "local", "timeout_min": 10}, **one))
    assert list((run / ".submitit").rglob("*_log.out"))  # submitit ran it
    try:
        compare.run(tiny(run, checkpoint, seeds=[0, 1], launcher="ray",
                         launcher_options={"num_cpus": 1, "include_dashboard": False}, **one))
    finally:
        ray.shutdown()
    summaries = [run / "offroad-2ag" / "mlp" / f"seed{s}" / "summary.json" for s in (0, 1)]
    made = [p.stat().st_mtime_ns for p in summaries]
    compare.run(tiny(run, checkpoint, seeds=[0, 1], **one))
    assert [p.stat().st_mtime_ns for p in summaries] == made
    log = (run / "compare.log").read_text()
    assert log.count(f"reuse {summaries[0].parent}") == 2 and log.count(f"reuse {summaries[1].parent}") == 1
    for seed in (0, 1):
        same_first_iteration(run, alone, seed)


def test_an_unknown_launcher_or_a_missing_extra_is_refused(monkeypatch) -> None:
    """The launcher's options come from the command line as docs/scaling.md gives them; a bad launcher or
    one whose extra is missing is refused, naming the valid ones or the extra."""
    from marl_vlcm import configs
    from marl_vlcm.experiments import launchers

    node, _ = configs.compose("compare", ["launcher=submitit", "+launcher_options={cluster: slurm, timeout_min: 720}"])
    assert OmegaConf.to_object(node).launcher_options == {"cluster": "slurm", "timeout_min": 720}

    with pytest.raises(ValueError, match="launcher='slurm' is invalid; valid: local, submitit, ray"):
        compare.validate(CompareConfig(critics=["mlp"], launcher="slurm"))
    with pytest.raises(ValueError, match="launcher=local takes no launcher_options"):
        launchers.check_launcher("local", {"cluster": "local"})
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the extra were not installed
    with pytest.raises(ValueError, match=r"launcher=ray needs ray: pip install 'marl-vlcm\[distributed\]'"):
        launchers.check_launcher("ray", {})


def test_threads_are_passed_but_not_recorded() -> None:
    cfg = CompareConfig(mlp_checkpoint=None, critics=["mlp"], threads=1)
    task = cfg.tasks[0]
    config, _ = compare.train_config(cfg, task, "mlp", 0, Path("x"))
    assert config.threads == 1
    unthreaded, _ = compare.train_config(CompareConfig(critics=["mlp"]), task, "mlp", 0, Path("x"))
    assert runs.record("mlp", config) == runs.record("mlp", unthreaded)
    with pytest.raises(ValueError, match="parallel=0 is invalid"):
        compare.validate(CompareConfig(critics=["mlp"], parallel=0))


def test_record_differences_ignore_an_old_records_code() -> None:
    """A record no longer holds the code (its steps' code records do); an older version's ``code`` key
    compares equal on the rest."""
    record = {"args": ["seed=0"], "checkpoints": {}}
    old = {**record, "code": {"version": "0.1.0", "scoped_sha256": "a"}, "replayed": [{"code": "x"}]}
    assert grid.record_differences(record, record) == [] and grid.record_differences(old, record) == []
    nested = {**record, "config": {"algorithm": {"gamma": 0.99}}}
    assert grid.record_differences(nested, {**record, "config": {"algorithm": {"gamma": 0.9}}}) == [
        "config changed in algorithm.gamma (0.99 -> 0.9)"]
    assert "no compare_run.json" in grid.record_differences(None, record, "compare_run.json")[0]
    config, _ = compare.train_config(CompareConfig(critics=["mlp"]), CompareTask(), "mlp", 0, Path("r"))
    assert set(runs.record("mlp", config)) == {"config", "checkpoints"}


def test_a_train_runs_code_record_changes_with_the_modules_it_imported_only(tmp_path: Path) -> None:
    """The code record a ``marl-vlcm train`` child writes (a fresh interpreter, as a grid runs it), against
    copies of this package: a module it imported, moved and renamed with its importers updated, shows no
    change (1); a code edit to one it imported shows one (2); an edit to another critic's, world family's
    or job's module, which it never imported, shows none (3)."""
    import re
    import subprocess
    import sys

    from marl_vlcm import provenance

    run_dir = tmp_path / "run"
    train = ["env=offroad-2ag", "critic=mlp", "critic.hidden=[16]", f"run_dir={run_dir}", "total_frames=40",
             "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10", "logger.wandb=false", "algorithm.epochs=1",
             "algorithm.minibatches=2", "actor.hidden=[16]", "eval.episodes=0"]
    subprocess.run([sys.executable, "-m", "marl_vlcm.cli", "train", *train], capture_output=True, check=True)
    record = json.loads((run_dir / "code.json").read_text())
    assert {"marl_vlcm.jobs.train", "marl_vlcm.algorithms.mappo", "marl_vlcm.metrics"} <= set(record["modules"])
    never = ("marl_vlcm.critics.vlcm.critic", "marl_vlcm.envs.rware.batch", "marl_vlcm.jobs.collect",
             "marl_vlcm.experiments.stats")
    assert not set(never) & set(record["modules"]) and provenance.code_changes(record) == []

    def package_copy(name: str) -> Path:
        root = tmp_path / name / "marl_vlcm"
        shutil.copytree(provenance.package_root(), root, ignore=shutil.ignore_patterns("__pycache__", "conf"))
        return root

    moved = package_copy("moved")  # (1) metrics.py -> shared/run_metrics.py, every importer updated
    (moved / "shared").mkdir()
    shutil.move(moved / "metrics.py", moved / "shared" / "run_metrics.py")
    for path in moved.rglob("*.py"):
        text = path.read_text()
        new = re.sub(r"marl_vlcm\.metrics\b", "marl_vlcm.shared.run_metrics", text)
        if new != text:
            path.write_text(new)
    assert provenance.code_changes(record, moved) == []
    edited = package_copy("edited")  # (2) a code edit to a module it imported
    text = (edited / "algorithms" / "mappo.py").read_text()
    (edited / "algorithms" / "mappo.py").write_text(text.replace("def ", "def _unused():\n    return 0\n\n\ndef ", 1))
    assert provenance.code_changes(record, edited) == ["marl_vlcm.algorithms.mappo"]
    other = package_copy("other")  # (3) modules it never imported
    for module in never:
        path = other / Path(*module.split(".")[1:]).with_suffix(".py")
        path.write_text(path.read_text() + "\n\ndef _added():\n    return 1\n")
    assert provenance.code_changes(record, other) == []


def test_each_mappo_seed_loads_its_pretraining_seed(tmp_path: Path) -> None:
    """``mlp_checkpoints=[a, b]``: MAPPO seed k loads entry k mod 2, its run record fingerprints that one,
    and ``results.json``'s provenance lists which seeds load which; a single and a list together are refused."""
    from marl_vlcm.experiments.compare.runs import checkpoint_provenance, record

    paths = [str(mlp_checkpoint(tmp_path / f"mlp{i}", i)) for i in range(2)]
    cfg = CompareConfig(mlp_checkpoints=paths, critics=["mlp-pretrained"], seeds=[0, 1, 2])
    task = cfg.tasks[0]
    configs = [compare.train_config(cfg, task, "mlp-pretrained", s, Path("r"))[0] for s in range(3)]
    assert [c.critic.checkpoint for c in configs] == [paths[i] for i in (0, 1, 0)]
    records = [record("mlp-pretrained", c) for c in configs[:2]]
    assert records[0]["checkpoints"]["mlp"] != records[1]["checkpoints"]["mlp"]  # each seed's own weights
    provenance = checkpoint_provenance(cfg)["mlp_checkpoint"]
    assert [row["mappo_seeds"] for row in provenance] == [[0, 2], [1]]
    compare.validate(cfg)
    with pytest.raises(ValueError, match="mlp_checkpoint= and mlp_checkpoints= are both set"):
        compare.validate(CompareConfig(mlp_checkpoint=paths[0], mlp_checkpoints=paths, critics=["mlp-pretrained"]))


def test_a_task_loads_its_own_pretrained_critics(tmp_path: Path) -> None:
    """A task's own ``mlp_checkpoints`` (a language task's critics pretrained on ``id-lang``) replace the
    job's for its runs only; the provenance names which tasks load which; a task without any is refused."""
    from marl_vlcm.experiments.compare.runs import checkpoint_provenance

    job, own = (str(mlp_checkpoint(tmp_path / name, i)) for i, name in enumerate(("job", "own")))
    cfg = CompareConfig(mlp_checkpoint=job, critics=["mlp-pretrained"], seeds=[0, 1])
    cfg.tasks[3].mlp_checkpoints = [own]

    def loaded(task: int) -> str:
        return compare.train_config(cfg, cfg.tasks[task], "mlp-pretrained", 0, Path("r"))[0].critic.checkpoint

    assert loaded(3) == own and loaded(0) == job
    rows = {row["path"]: row for row in checkpoint_provenance(cfg)["mlp_checkpoint"]}
    assert rows[own]["tasks"] == [cfg.tasks[3].name] and cfg.tasks[3].name not in rows[job]["tasks"]
    compare.validate(cfg)
    cfg.mlp_checkpoint = None
    with pytest.raises(ValueError, match=f"task {cfg.tasks[0].name} has neither"):
        compare.validate(cfg)


def test_compare_tables_lay_out_the_finished_tasks_only() -> None:
    """``marl-vlcm compare-tables`` on the committed report, one task marked as still waiting for seeds: a
    table per task with all its runs, a row per critic, and a contrast bolded exactly where the report
    declares it."""
    from marl_vlcm.experiments import compare_tables as tables

    root = Path(__file__).resolve().parents[1]
    report = json.loads((root / "benchmarks/results/compare-paper/results.json").read_text())
    seeds = {t["name"]: len(t["seeds"]) for t in report["config"]["tasks"]}
    last = list(report["tasks"])[-1]
    report["tasks"][last]["verdict"]["kind"] = "seeds"  # as a partial grid's report marks a task
    done = {n: t for n, t in report["tasks"].items() if tables.finished(t)}
    waiting = set(report["tasks"]) - set(done)
    assert done and waiting
    text = "\n".join(tables.contrast_table(done))
    for name, task in done.items():
        rows = tables.critic_table(name, task, seeds[name], 1)
        assert [r.split("`")[1] for r in rows if r.startswith("| `")] == list(task["critics"])
        for contrast in task["contrasts"].values():
            ci = contrast[task["basis"]["measure"]]
            assert (f"{tables.contrast_figure(ci)}**" in text) == ci["declared"]
    assert not any(f"`{name}` (" in text for name in waiting)


def test_compare_tables_take_the_report_as_their_bare_argument(capsys: pytest.CaptureFixture) -> None:
    """``marl-vlcm compare-tables RESULTS`` prints the tables of every finished task of the report."""
    results = Path(__file__).resolve().parents[1] / "benchmarks/results/compare-paper/results.json"
    report = json.loads(results.read_text())
    cli.main(["compare-tables", str(results)])
    out = capsys.readouterr().out
    finished = [n for n, t in report["tasks"].items() if t["verdict"]["kind"] != "seeds"]
    assert finished and all(f"**`{name}`** (" in out for name in finished) and "Paired contrasts" in out


def test_swapped_checkpoints_are_named_by_compare_s_own_keys(tmp_path: Path) -> None:
    """An MLP checkpoint given as ``checkpoint=`` and an MA-VLCM one as ``mlp_checkpoint=``: the error names
    compare's settings, not the ``critic.checkpoint`` of a train run."""
    from marl_vlcm.critics.checkpoint import FORMAT, FORMAT_VERSION

    mlp = mlp_checkpoint(tmp_path / "mlp", 0)
    vlcm = tmp_path / "vlcm"
    vlcm.mkdir()
    (vlcm / "config.json").write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION}))
    task = CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})
    small = dict(tasks=[task], seeds=[0], total_frames=80, frames_per_batch=40,
                 env=CompareEnv(num_envs=2, max_steps=10), eval_episodes=2, run_dir=str(tmp_path / "run"))
    with pytest.raises(ValueError, match=rf"checkpoint={mlp} is a `marl-vlcm pretrain-mlp` checkpoint, but "
                                         r"checkpoint takes a `marl-vlcm pretrain` one: give it as mlp_checkpoint="):
        compare.validate(CompareConfig(checkpoint=str(mlp), mlp_checkpoint=str(vlcm),
                                       critics=["mlp-pretrained", "vlcm-frozen"], **small))
    with pytest.raises(ValueError, match=rf"mlp_checkpoint={vlcm} is a `marl-vlcm pretrain` checkpoint, but "
                                         r"mlp_checkpoint takes a `marl-vlcm pretrain-mlp` one"):
        compare.validate(CompareConfig(mlp_checkpoint=str(vlcm), critics=["mlp-pretrained"], **small))
    with pytest.raises(ValueError, match=r"task offroad-2ag: checkpoints\[0\]=.* is a `marl-vlcm pretrain-mlp`"):
        compare.validate(CompareConfig(critics=["vlcm-frozen"], **{**small, "tasks": [
            CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24}, checkpoints=[str(mlp)])]}))


def test_eval_points_that_batch_ends_cannot_hold_are_refused() -> None:
    """Evaluations fall on batch ends: 64 batches hold 16 evaluations (every 4) but not 7."""
    assert compare_config.eval_every_frames("t", 1_228_800, 19_200, 16) == 76_800
    assert compare_config.eval_every_frames("t", 4_992_000, 16_000, 16) == 320_000  # 15 + the final one
    with pytest.raises(ValueError, match=r"eval_points=7 is invalid for task t: its 64 batches .*"
                                         r"nearest valid: 6 or 8"):
        compare_config.eval_every_frames("t", 1_228_800, 19_200, 7)
    cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(compare.CompareConfig),
                                              {"eval_points": 7, "critics": ["mlp"]}))
    with pytest.raises(ValueError, match="eval_points=7 is invalid for task offroad-3ag-t0"):
        compare.validate(cfg)


@pytest.mark.faults
def test_compare_refuses_a_vlcm_critic_without_its_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """``critics=[mlp,vlcm-frozen]`` without ``checkpoint=`` is refused before any work, as
    ``mlp-pretrained`` without ``mlp_checkpoint=`` is (it would train an untrained VLCM)."""
    for critic, setting in (("vlcm-frozen", "checkpoint"), ("vlcm-lora", "checkpoint"),
                            ("mlp-pretrained", "mlp_checkpoint")):
        fails(["compare", f"critics=[mlp,{critic}]", f"run_dir={tmp_path / critic}", "report_only=true"], capsys,
              f"critic {critic} needs {setting}=")
        assert not any((tmp_path / critic).rglob("*"))  # nothing written (Hydra made the folder)


@pytest.mark.faults
@pytest.mark.parametrize("bad, message", [
    (["frames_per_batch=-40"], r"frames_per_batch=-40 is invalid; valid: a positive integer"),
    (["env.num_envs=3"],
     r"frames_per_batch=40 is invalid: it must be a multiple of env.num_envs \* collector.workers = 3"),
    (["tasks=[{name: x, env: offroad-3agg, split: id}]"], r"offroad-3agg.*(valid|[Aa]vailable)"),
    (["seeds=[-1]"], r"seeds=\[-1\] is invalid; valid: one or more integers >= 0"),
    (["total_frames=10"], r"total_frames=10 is invalid: less than one batch"),
    (["total_frames=100"], r"total_frames=100 is invalid: it must be a multiple of frames_per_batch = 40 .*"
                           r"nearest valid: 80 or 120"),
    (["tasks=[{name: x, env: offroad-2ag, split: idd}]"], r"split='idd' is invalid; valid: id, ood"),
], ids=["negative-batch", "indivisible-envs", "unknown-env", "negative-seed", "under-one-batch", "cut-budget",
        "misspelt-split"])
def test_compare_validates_every_argument_and_its_runs_before_the_first_run(tmp_path: Path, bad: list[str],
                                                                            message: str, capsys: pytest.CaptureFixture,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """each bad argument is refused up front with the bad value and what is valid, not
    inside a child with "see train.log"."""
    from marl_vlcm.experiments import grid

    monkeypatch.setattr(grid, "run_job", lambda *a, **k: pytest.fail("a run was started"))
    tiny = ["critics=[mlp]", "seeds=[0]", "total_frames=80", "frames_per_batch=40", "env.num_envs=2",
            "env.max_steps=10",
            "eval_episodes=2", "eval_points=2", "tasks=[{name: t, env: offroad-2ag, split: id}]"]
    args = [a for a in tiny if a.split("=")[0] not in {b.split("=")[0] for b in bad}] + bad
    fails(["compare", f"run_dir={tmp_path / 'run'}", *args], capsys, message)
    assert not any((tmp_path / "run").rglob("*"))  # refused before anything was written (Hydra made the folder)
