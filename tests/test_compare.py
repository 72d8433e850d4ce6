"""``marl-vlcm compare``: the protocol's defaults, a tiny end-to-end comparison (2 tasks x 2 critics x 3 seeds)
with its report and JSON, and run-by-run reuse (same arguments, code and checkpoints) or rerun (changed)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli, grid
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained
from marl_vlcm.jobs import compare
from marl_vlcm.jobs.compare import CompareConfig, CompareTask, runs
from marl_vlcm.jobs.compare import config as compare_config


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
    mlp = compare.train_args(cfg, tasks["offroad-3ag-t0"], "mlp", 0, Path("r"))
    vlcm = compare.train_args(cfg, tasks["offroad-3ag-t0"], "vlcm-lora", 0, Path("r"))
    assert "critic.hidden=[128, 128]" in mlp and not any(a.startswith("critic.hidden") for a in vlcm)
    assert {"critic.checkpoint=vlcm", "algorithm.value_norm=false", "critic.mode=lora"} <= set(vlcm)
    shared = lambda args: {a for a in args if not a.startswith(("critic", "algorithm.value_norm"))}  # noqa: E731
    assert shared(mlp) == shared(vlcm)  # the same frames and hyperparameters but the critic's own
    assert {"env.num_envs=128", "total_frames=1228800", "eval.every_frames=76800"} <= set(mlp)
    pretrained = compare.train_args(cfg, tasks["rware-tiny-2ag"], "mlp-pretrained", 1, Path("r"))
    assert {"critic.checkpoint=mlp", "total_frames=4992000", "env.num_envs=32"} <= set(pretrained)


@pytest.mark.parametrize("critic", list(compare.CRITICS))
@pytest.mark.parametrize("task", ["offroad-5ag-t7", "rware-tiny-4ag"])
def test_every_protocol_run_composes_as_a_train_config(task: str, critic: str, capsys) -> None:
    cfg = CompareConfig(checkpoint="vlcm", mlp_checkpoint="mlp")
    args = compare.train_args(cfg, next(t for t in cfg.tasks if t.name == task), critic, 0, Path("r"))
    cli.main(["train", *args, "--cfg", "job"])  # Hydra composes it (a key a config lacks would fail)
    printed = capsys.readouterr().out
    assert "total_frames:" in printed and "checkpoint:" in printed


def test_bad_settings_are_refused_before_any_run() -> None:
    with pytest.raises(ValueError, match=r"critics \['nope'\] are invalid; valid: mlp, mlp-obs, mlp-pretrained"):
        compare.validate(CompareConfig(critics=["nope"]))
    with pytest.raises(ValueError, match="mlp-pretrained needs mlp_checkpoint="):
        compare.validate(CompareConfig(critics=["mlp-pretrained"]))
    with pytest.raises(ValueError, match="needs eval_episodes > 0"):
        compare.validate(CompareConfig(critics=["mlp"], eval_episodes=0))


def in_process(job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False,
               **_: object) -> None:
    """``grid.run_job`` without a subprocess (the same CLI, minus an interpreter start per run)."""
    cli.main([job, *args])


def mlp_checkpoint(path: Path, seed: int) -> Path:
    torch.manual_seed(seed)
    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    return save_pretrained(path, ObservationValueNet(cfg), cfg, {"note": "untrained, for the smoke test"})


def tiny(root: Path, checkpoint: Path, **kw) -> CompareConfig:
    tasks = [CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24}),
             CompareTask("rware-tiny-2ag", "rware-tiny-2ag", "ood")]
    settings = dict(run_dir=str(root), mlp_checkpoint=str(checkpoint), tasks=tasks,
                    critics=["mlp", "mlp-obs", "mlp-pretrained"],
                    seeds=[0, 1, 2], total_frames=80, frames_per_batch=40, num_envs=2, max_steps=10, eval_episodes=2,
                    eval_points=2, reference_episodes=1, bootstrap_reps=100,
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
    assert saved["code"]["source_sha256"] and "offroad" in saved["aggregate"]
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
        assert "arguments changed" in (run / "compare.log").read_text()
        # the pretrained critic's checkpoint changes: its run is rerun, and the log says why
        mlp_checkpoint(checkpoint, 1)
        compare.run(tiny(run, checkpoint, critics=["mlp-pretrained"], **one))
        assert "checkpoints changed in mlp (" in (run / "compare.log").read_text()


def test_a_run_of_other_code_is_reused_when_its_first_iteration_replays_exactly(smoke) -> None:
    root, checkpoint, _ = smoke
    run = root / "replay"
    shutil.copytree(root / "run", run)
    one = dict(tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], seeds=[1], critics=["mlp"])
    run_dir = run / "offroad-2ag" / "mlp" / "seed1"
    saved, summary = run_dir / "compare_run.json", run_dir / "summary.json"

    def made_by_other_code() -> None:
        record = json.loads(saved.read_text())
        saved.write_text(json.dumps({**record, "code": {"version": "0.0.9", "scoped_sha256": "other"}}))

    made_by_other_code()
    before = summary.stat().st_mtime_ns
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        with pytest.raises(SystemExit, match="no run of this grid is finished"):  # a report leaves it out, saying why
            compare.run(tiny(run, checkpoint, report_only=True, replay=True, **one))
        assert f"left out {run_dir}: made by other code" in (run / "compare.log").read_text()
        compare.run(tiny(run, checkpoint, replay=True, **one))
        assert summary.stat().st_mtime_ns == before  # reused, not rerun
        record = json.loads(saved.read_text())
        assert record["code"] != {"version": "0.0.9", "scoped_sha256": "other"}
        assert record["replayed"][0]["code"] == {"version": "0.0.9", "scoped_sha256": "other"}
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


def test_threads_are_passed_but_not_recorded() -> None:
    cfg = CompareConfig(mlp_checkpoint=None, critics=["mlp"], threads=1)
    task = cfg.tasks[0]
    args = compare.train_args(cfg, task, "mlp", 0, Path("x"))
    assert "threads=1" in args
    assert runs.record(cfg, args, "mlp") == \
        runs.record(CompareConfig(critics=["mlp"]), compare.train_args(CompareConfig(critics=["mlp"]), task, "mlp",
                                                                        0, Path("x")), "mlp")
    with pytest.raises(ValueError, match="parallel=0 is invalid"):
        compare.validate(CompareConfig(critics=["mlp"], parallel=0))


def test_record_differences_name_the_code_change() -> None:
    record = {"args": ["seed=0"], "code": {"version": "0.1.0", "scoped_sha256": "a"}, "checkpoints": {}}
    assert grid.record_differences(record, record) == []
    changed = {**record, "code": {"version": "0.1.0", "scoped_sha256": "b"}}
    assert grid.record_differences(record, changed) == ["code changed in scoped_sha256 (a -> b)"]
    nested = {**record, "config": {"algorithm": {"gamma": 0.99}}}
    assert grid.record_differences(nested, {**record, "config": {"algorithm": {"gamma": 0.9}}}) == [
        "config changed in algorithm.gamma (0.99 -> 0.9)"]
    assert grid.code_alone_differs(record, changed) and not grid.code_alone_differs(record, {**changed, "args": []})
    assert "no compare_run.json" in grid.record_differences(None, record, "compare_run.json")[0]


SCOPE_PROBE = """
import json, sys
from marl_vlcm import cli, grid
try:
    cli.main(["train", *sys.argv[1:]])
finally:
    print("MODULES " + json.dumps(sorted(m.__file__ for n, m in list(sys.modules.items())
                                          if n.startswith("marl_vlcm") and getattr(m, "__file__", None))))
"""


@pytest.mark.parametrize("args", [
    ["env=offroad-3ag", "critic=mlp", "critic.hidden=[16]"],
    ["env=rware-tiny-2ag", "critic=vlcm", "preset=vlcm"]], ids=["offroad-mlp", "rware-vlcm"])
def test_a_train_run_imports_only_code_in_its_scope(args: list[str], tmp_path: Path) -> None:
    """A run's code hash leaves out the files :func:`grid.out_of_scope` names: a train run in a fresh
    interpreter must import none of them (else editing one would not rerun it)."""
    import subprocess
    import sys

    import marl_vlcm

    train = [*args, f"run_dir={tmp_path}", "total_frames=40", "frames_per_batch=40", "env.num_envs=2",
             "env.max_steps=10", "logger.wandb=false", "algorithm.epochs=1", "algorithm.minibatches=2",
             "actor.hidden=[16]", "eval.episodes=0"]
    out = subprocess.run([sys.executable, "-c", SCOPE_PROBE, *train], capture_output=True, text=True, check=True)
    package = Path(marl_vlcm.__file__).resolve().parent
    line = next(s for s in out.stdout.splitlines() if s.startswith("MODULES "))
    imported = [Path(f).resolve().relative_to(package).as_posix() for f in json.loads(line[len("MODULES "):])]
    assert "jobs/train.py" in imported
    assert [f for f in imported if grid.out_of_scope(f, train)] == []
    scope = {r for r, _ in grid.code_files(package) if not grid.out_of_scope(r, train)}
    assert ("envs/rware/batch.py" in scope) == args[0].startswith("env=rware")  # the other family is left out
    assert ("conf/preset/vlcm.yaml" in scope) == ("preset=vlcm" in args)


def test_editing_another_critic_or_world_leaves_a_run_in_scope_unchanged() -> None:
    mlp_offroad = ["env=offroad-3ag", "critic=mlp"]
    assert grid.out_of_scope("critics/vlcm/critic.py", mlp_offroad)
    assert not grid.out_of_scope("critics/vlcm/config.py", mlp_offroad)  # train registers every config
    assert grid.out_of_scope("envs/rware/batch.py", mlp_offroad)
    assert grid.out_of_scope("conf/preset/rware.yaml", mlp_offroad)
    assert grid.out_of_scope("jobs/collect.py", mlp_offroad)
    assert not grid.out_of_scope("envs/offroad/world.py", ["env=rware-tiny-2ag", "critic=mlp"])
    assert not grid.out_of_scope("critics/mlp/model.py", ["env=offroad-3ag", "critic=my-plugin"])
    for kept in ("jobs/train.py", "algorithms/mappo.py", "critics/base.py", "envs/torchrl_env.py"):
        assert not grid.out_of_scope(kept, mlp_offroad)


def test_each_mappo_seed_loads_its_pretraining_seed(tmp_path: Path) -> None:
    """``mlp_checkpoints=[a, b]``: MAPPO seed k loads entry k mod 2, its run record fingerprints that one,
    and ``results.json``'s provenance lists which seeds load which; a single and a list together are refused."""
    from marl_vlcm.jobs.compare.runs import checkpoint_provenance, record

    paths = [str(mlp_checkpoint(tmp_path / f"mlp{i}", i)) for i in range(2)]
    cfg = CompareConfig(mlp_checkpoints=paths, critics=["mlp-pretrained"], seeds=[0, 1, 2])
    task = cfg.tasks[0]
    loaded = [next(a for a in compare.train_args(cfg, task, "mlp-pretrained", s, Path("r"))
                   if a.startswith("critic.checkpoint=")) for s in range(3)]
    assert loaded == [f"critic.checkpoint={paths[i]}" for i in (0, 1, 0)]
    records = [record(cfg, compare.train_args(cfg, task, "mlp-pretrained", s, Path("r")), "mlp-pretrained")
               for s in range(2)]
    assert records[0]["checkpoints"]["mlp"] != records[1]["checkpoints"]["mlp"]  # each seed's own weights
    provenance = checkpoint_provenance(cfg)["mlp_checkpoint"]
    assert [row["mappo_seeds"] for row in provenance] == [[0, 2], [1]]
    compare.validate(cfg)
    with pytest.raises(ValueError, match="mlp_checkpoint= and mlp_checkpoints= are both set"):
        compare.validate(CompareConfig(mlp_checkpoint=paths[0], mlp_checkpoints=paths, critics=["mlp-pretrained"]))


def test_a_task_loads_its_own_pretrained_critics(tmp_path: Path) -> None:
    """A task's own ``mlp_checkpoints`` (a language task's critics pretrained on ``id-lang``) replace the
    job's for its runs only; the provenance names which tasks load which; a task without any is refused."""
    from marl_vlcm.jobs.compare.runs import checkpoint_provenance

    job, own = (str(mlp_checkpoint(tmp_path / name, i)) for i, name in enumerate(("job", "own")))
    cfg = CompareConfig(mlp_checkpoint=job, critics=["mlp-pretrained"], seeds=[0, 1])
    cfg.tasks[3].mlp_checkpoints = [own]

    def loaded(task: int) -> str:
        return next(a for a in compare.train_args(cfg, cfg.tasks[task], "mlp-pretrained", 0, Path("r"))
                    if a.startswith("critic.checkpoint="))

    assert loaded(3) == f"critic.checkpoint={own}" and loaded(0) == f"critic.checkpoint={job}"
    rows = {row["path"]: row for row in checkpoint_provenance(cfg)["mlp_checkpoint"]}
    assert rows[own]["tasks"] == [cfg.tasks[3].name] and cfg.tasks[3].name not in rows[job]["tasks"]
    compare.validate(cfg)
    cfg.mlp_checkpoint = None
    with pytest.raises(ValueError, match=f"task {cfg.tasks[0].name} has neither"):
        compare.validate(cfg)


def test_compare_tables_lay_out_the_finished_tasks_only() -> None:
    """``benchmarks/compare_tables.py`` on the committed report, one task marked as still waiting for seeds: a
    table per task with all its runs, a row per critic, and a contrast bolded exactly where the report
    declares it."""
    import importlib.util

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("compare_tables", root / "benchmarks" / "compare_tables.py")
    tables = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(tables)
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


def test_swapped_checkpoints_are_named_by_compare_s_own_keys(tmp_path: Path) -> None:
    """An MLP checkpoint given as ``checkpoint=`` and an MA-VLCM one as ``mlp_checkpoint=``: the error names
    compare's settings, not the ``critic.checkpoint`` of a train run."""
    from marl_vlcm.hub import FORMAT, FORMAT_VERSION

    mlp = mlp_checkpoint(tmp_path / "mlp", 0)
    vlcm = tmp_path / "vlcm"
    vlcm.mkdir()
    (vlcm / "config.json").write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION}))
    task = CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})
    small = dict(tasks=[task], seeds=[0], total_frames=80, frames_per_batch=40, num_envs=2, max_steps=10,
                 eval_episodes=2, run_dir=str(tmp_path / "run"))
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
