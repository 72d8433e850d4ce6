"""The grid runner (:mod:`marl_vlcm.experiments.grid`): its reuse rule case by case with a stand-in job (no
training) over a stand-in package (a code edit, move or rename: which runs it reruns), and the thread count
of its children."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from marl_vlcm import provenance
from marl_vlcm.experiments import grid

from conftest import in_process

# a stand-in package: a run imports ``marl_vlcm``, ``.algo`` and ``.util`` (``algo`` imports ``util``), never ``.other``
PACKAGE = {"__init__.py": '"""The package."""\n',
           "algo.py": "from marl_vlcm.util import scale\n\n\ndef step(x):\n    return scale(x) + 1\n",
           "util.py": "def scale(x):\n    return 2 * x\n",
           "other.py": "def unused():\n    return 0\n"}
IMPORTED = ("marl_vlcm", "marl_vlcm.algo", "marl_vlcm.util")


class FakeJobs:
    """Stands in for ``grid.run_job``: each call writes its step's done file and the code record of a job
    that imported :data:`IMPORTED` of the package at ``package`` (and records the call)."""

    def __init__(self, package: Path, fail: set[str] = frozenset()) -> None:
        self.calls: list[list[str]] = []
        self.package, self.fail = package, fail

    def __call__(self, job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False,
                 **_: object) -> None:
        self.calls.append(args)
        run_dir = Path(next(a for a in args if a.startswith("run_dir=")).split("=", 1)[1])
        if run_dir.name in self.fail:
            raise RuntimeError(f"marl-vlcm {job} failed; see {log}")
        run_dir.mkdir(parents=True, exist_ok=True)
        (run_dir / "summary.json").write_text(json.dumps({"args": args}))
        today = provenance.package_digests(self.package)
        (run_dir / "code.json").write_text(json.dumps({"version": "1", "modules": {m: today[m] for m in IMPORTED}}))


def one_run(root: Path, name: str = "seed0", record: dict | None = None, replay=None) -> grid.GridRun:
    run_dir = root / name
    step = grid.Step("train", [f"run_dir={run_dir}", "seed=0"], run_dir / "summary.json", run_dir / "train.log",
                     run_dir / "checkpoint.pt")
    return grid.GridRun(name, run_dir, [step], record, replay)


RECORD = {"args": ["seed=0"], "checkpoints": {}}


@pytest.fixture
def package(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """The stand-in package (:data:`PACKAGE`), which the grid takes for this code."""
    root = tmp_path / "src" / "marl_vlcm"
    for relative, text in PACKAGE.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(text)
    monkeypatch.setattr(provenance, "package_root", lambda: root)
    return root


@pytest.fixture
def jobs(monkeypatch: pytest.MonkeyPatch, package: Path) -> FakeJobs:
    fake = FakeJobs(package)
    monkeypatch.setattr(grid, "run_job", fake)
    return fake


def edit(path: Path, text: str) -> None:
    """Rewrite a module (its mtime moved on, so a digest cached by mtime cannot hide the edit)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    os.utime(path, ns=(path.stat().st_atime_ns, path.stat().st_mtime_ns + 10**9))


def test_a_run_is_started_then_reused_then_rerun_into_numbered_stale_folders(jobs: FakeJobs, tmp_path: Path) -> None:
    logged: list[str] = []
    assert grid.run_grid([one_run(tmp_path, record=RECORD)], log=logged.append) == {"seed0": True}
    assert len(jobs.calls) == 1 and json.loads((tmp_path / "seed0" / "grid_run.json").read_text()) == RECORD
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=logged.append)
    assert len(jobs.calls) == 1 and logged[-1].startswith(f"reuse {tmp_path / 'seed0'}")
    other = {**RECORD, "args": ["seed=0", "algorithm.gamma=0.9"]}
    grid.run_grid([one_run(tmp_path, record=other)], log=logged.append)  # another record: rerun, the old kept
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=logged.append)  # back again: rerun, that one kept
    assert len(jobs.calls) == 3
    assert json.loads((tmp_path / "seed0.stale1" / "grid_run.json").read_text()) == RECORD
    assert json.loads((tmp_path / "seed0.stale2" / "grid_run.json").read_text()) == other
    assert "arguments changed (was [], now ['algorithm.gamma=0.9'])" in "\n".join(logged)
    assert grid.is_stale(tmp_path / "seed0.stale2" / "summary.json") and not grid.is_stale(tmp_path / "seed0")


def test_a_record_names_checkout_paths_relative_so_another_clone_reuses_the_run(jobs: FakeJobs, tmp_path: Path,
                                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    first, second = tmp_path / "clone-a", tmp_path / "clone-b"
    record = lambda checkout: {**RECORD, "args": [f"data.train=[{checkout}/runs/data/t0]"]}  # noqa: E731
    monkeypatch.setattr(grid, "CHECKOUT", first)
    grid.run_grid([one_run(first / "runs", record=record(first))], log=print)
    saved = json.loads((first / "runs" / "seed0" / "grid_run.json").read_text())
    assert saved["args"] == ["data.train=[<checkout>/runs/data/t0]"]
    (first / "runs").rename(tmp_path / "moved")
    (second).mkdir()
    (tmp_path / "moved").rename(second / "runs")
    monkeypatch.setattr(grid, "CHECKOUT", second)
    logged: list[str] = []
    grid.run_grid([one_run(second / "runs", record=record(second))], log=logged.append)
    assert len(jobs.calls) == 1 and logged[-1].startswith("reuse")
    assert grid.portable({"a": [f"{second}/x", f"{second}2/x"], f"{second}/c": 1}, second) == {
        "a": ["<checkout>/x", f"{second}2/x"], "<checkout>/c": 1}


def test_an_unfinished_run_resumes_from_its_checkpoint_and_report_only_runs_nothing(jobs: FakeJobs,
                                                                                    tmp_path: Path) -> None:
    run_dir = tmp_path / "seed0"
    run_dir.mkdir()
    (run_dir / "grid_run.json").write_text(json.dumps(RECORD))
    (run_dir / "checkpoint.pt").write_bytes(b"state")
    assert grid.run_grid([one_run(tmp_path, record=RECORD)], report_only=True, log=print) == {"seed0": False}
    assert jobs.calls == []
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=print)
    assert jobs.calls == [[f"run_dir={run_dir}", "seed=0", "resume=true"]]
    # a garbled done file with nothing to resume from: not finished, the folder kept aside
    (run_dir / "checkpoint.pt").unlink()
    (run_dir / "summary.json").write_text("{not json")
    logged: list[str] = []
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=logged.append)
    assert f"{run_dir / 'summary.json'} is not valid JSON" in logged[0] and "counts as not finished" in logged[0]
    assert (tmp_path / "seed0.stale1" / "summary.json").read_text() == "{not json" and len(jobs.calls) == 2


def test_a_moved_or_renamed_module_that_a_run_imported_reuses_the_run(jobs: FakeJobs, package: Path) -> None:
    """(1) ``util`` renamed and moved to ``shared/tools``, its importer ``algo`` updated: the finished run is
    reused (no replay asked), whatever the comments and docstrings the move brought."""
    root = package.parent.parent / "runs"
    grid.run_grid([one_run(root, record=RECORD)], log=print)
    (package / "util.py").unlink()
    edit(package / "shared" / "__init__.py", "")
    edit(package / "shared" / "tools.py", '"""Moved here."""\n\n\ndef scale(x):  # doubled\n    return 2 * x\n')
    edit(package / "algo.py", PACKAGE["algo.py"].replace("marl_vlcm.util", "marl_vlcm.shared.tools"))
    logged: list[str] = []
    replay = lambda run: pytest.fail("a replay was asked for")  # noqa: E731
    assert grid.run_grid([one_run(root, record=RECORD, replay=replay)], log=logged.append) == {"seed0": True}
    assert len(jobs.calls) == 1 and logged[-1] == f"reuse {root / 'seed0'}: finished, with the same record and code"
    assert grid.code_differences(one_run(root)) == []


def test_an_edit_to_a_module_the_run_never_imported_reuses_the_run(jobs: FakeJobs, package: Path) -> None:
    """(3) ``other`` (which the run never imported) edited, and a module added: the run is reused."""
    root = package.parent.parent / "runs"
    grid.run_grid([one_run(root, record=RECORD)], log=print)
    edit(package / "other.py", "def unused():\n    return 1\n")
    edit(package / "new.py", "VALUE = 3\n")
    logged: list[str] = []
    grid.run_grid([one_run(root, record=RECORD)], log=logged.append)
    assert len(jobs.calls) == 1 and logged[-1].startswith(f"reuse {root / 'seed0'}: finished")


def test_a_code_edit_to_an_imported_module_replays_or_reruns_the_run(jobs: FakeJobs, package: Path) -> None:
    """(2) a change to ``util``'s code (which the run imported): a report reports the run, saying other code
    made it; a replay that reproduces it reuses it and refreshes its code record to this code; a replay that
    differs, or none, reruns it (the old run kept)."""
    root = package.parent.parent / "runs"
    run_dir = root / "seed0"
    grid.run_grid([one_run(root, record=RECORD)], log=print)
    before = json.loads((run_dir / "code.json").read_text())["modules"]
    edit(package / "util.py", "def scale(x):\n    return 3 * x\n")
    replays: list[str] = []
    same = one_run(root, record=RECORD, replay=lambda run: replays.append(run.name) or [])
    logged: list[str] = []
    assert grid.run_grid([same], report_only=True, log=logged.append) == {"seed0": True} and replays == []
    assert logged[-1].startswith(f"report {run_dir}: finished with the same record, made by other code "
                                 "(train: marl_vlcm.util)")
    grid.run_grid([same], log=logged.append)
    assert replays == ["seed0"] and len(jobs.calls) == 1 and "which this code's replay reproduces" in logged[-1]
    code = json.loads((run_dir / "code.json").read_text())
    assert code["modules"]["marl_vlcm.util"] == provenance.package_digests(package)["marl_vlcm.util"]
    assert code["replayed"][0]["changed"] == {"marl_vlcm.util": before["marl_vlcm.util"]}
    grid.run_grid([one_run(root, record=RECORD, replay=lambda run: pytest.fail("replayed again"))], log=print)
    assert len(jobs.calls) == 1  # refreshed: reused as it is
    edit(package / "algo.py", PACKAGE["algo.py"].replace("+ 1", "+ 2"))
    grid.run_grid([one_run(root, record=RECORD, replay=lambda run: ["eval/team_return"])], log=logged.append)
    assert "code changed (train: marl_vlcm.algo) and its replay differs in eval/team_return" in logged[-1]
    assert (root / "seed0.stale1").is_dir() and len(jobs.calls) == 2
    # no replay check: a code change reruns
    edit(package / "__init__.py", "VERSION = 2\n")
    grid.run_grid([one_run(root, record=RECORD)], log=logged.append)
    assert "no replay check for this run" in logged[-1] and len(jobs.calls) == 3 and (root / "seed0.stale2").is_dir()


def test_a_run_without_a_code_record_is_replayed_and_an_old_record_with_code_still_matches(
        jobs: FakeJobs, package: Path) -> None:
    """A run kept from before code records existed counts as made by other code; a saved record that still
    holds a ``code`` (an older version's) compares equal on the rest."""
    root = package.parent.parent / "runs"
    run_dir = root / "seed0"
    grid.run_grid([one_run(root, record=RECORD)], log=print)
    (run_dir / "code.json").unlink()
    (run_dir / "grid_run.json").write_text(json.dumps({**RECORD, "code": {"version": "0.1", "scoped_sha256": "a"}}))
    logged: list[str] = []
    assert grid.run_grid([one_run(root, record=RECORD)], report_only=True, log=logged.append) == {"seed0": True}
    assert "train: no code record (code.json" in logged[-1]
    grid.run_grid([one_run(root, record=RECORD, replay=lambda run: [])], log=logged.append)
    assert len(jobs.calls) == 1 and json.loads((run_dir / "grid_run.json").read_text()) == RECORD
    code = json.loads((run_dir / "code.json").read_text())  # no record to refresh: every module of this code
    assert code["modules"] == provenance.package_digests(package) and code["replayed"][0]["changed"]
    (run_dir / "code.json").unlink()
    grid.run_grid([one_run(root, record=RECORD)], log=logged.append)
    assert len(jobs.calls) == 2 and (root / "seed0.stale1").is_dir()


def test_an_unfinished_run_whose_finished_steps_ran_other_code_is_rerun(jobs: FakeJobs, package: Path) -> None:
    root = package.parent.parent / "runs"
    run_dir = root / "seed0"

    def two_steps() -> grid.GridRun:
        run = one_run(root, record=RECORD)
        run.steps.append(grid.Step("evaluate-critic", [f"run_dir={run_dir / 'evaluation'}"],
                                   run_dir / "evaluation" / "summary.json", run_dir / "evaluate.log"))
        return run

    grid.run_grid([one_run(root, record=RECORD)], log=print)  # the first step only
    edit(package / "util.py", "def scale(x):\n    return 3 * x\n")
    (run_dir / "evaluation").mkdir()
    logged: list[str] = []
    grid.run_grid([two_steps()], log=logged.append)
    assert "its finished steps were made by other code (train: marl_vlcm.util)" in logged[0]
    assert (root / "seed0.stale1" / "summary.json").is_file() and len(jobs.calls) == 3
    assert json.loads((run_dir / "evaluation" / "code.json").read_text())["modules"]


def test_runs_without_a_record_are_reused_when_finished_and_resumed_otherwise(jobs: FakeJobs, tmp_path: Path) -> None:
    grid.run_grid([one_run(tmp_path)], log=print)
    grid.run_grid([one_run(tmp_path)], log=print)
    assert len(jobs.calls) == 1 and not (tmp_path / "seed0" / "grid_run.json").exists()
    (tmp_path / "seed0" / "summary.json").unlink()
    (tmp_path / "seed0" / "checkpoint.pt").write_bytes(b"state")
    grid.run_grid([one_run(tmp_path)], log=print)
    assert jobs.calls[-1][-1] == "resume=true"


def test_a_failed_run_starts_no_other_and_the_grid_checks_its_runs(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path, package: Path) -> None:
    fake = FakeJobs(package, fail={"seed0"})
    monkeypatch.setattr(grid, "run_job", fake)
    runs = [one_run(tmp_path, f"seed{k}", RECORD) for k in range(3)]
    with pytest.raises(RuntimeError, match="failed; see"):
        grid.run_grid(runs, log=print)
    assert len(fake.calls) == 1
    with pytest.raises(ValueError, match="distinct names and folders"):
        grid.run_grid([runs[1], runs[1]], log=print)
    with pytest.raises(ValueError, match="parallel=0 is invalid"):
        grid.run_grid(runs, parallel=0, log=print)


def lock_is_held(run_dir: Path) -> bool:
    """Whether another open file holds ``run_dir``'s lock (a probe that takes and drops it when free)."""
    try:
        with grid.run_lock(run_dir):
            return False
    except grid.RunLockedError:
        return True


def test_a_run_held_by_another_grid_is_refused_and_its_job_keeps_the_lock(monkeypatch: pytest.MonkeyPatch,
                                                                         tmp_path: Path) -> None:
    run = one_run(tmp_path, record=RECORD)
    with grid.run_lock(run.run_dir):  # another grid, deciding or running this run
        with pytest.raises(grid.RunLockedError, match=rf"seed0 is being run by another process \(pid {os.getpid()};"):
            grid.run_grid([run], log=print)
        assert not run.run_dir.exists()  # nothing decided, written or moved
        assert grid.run_grid([run], report_only=True, log=print) == {"seed0": False}  # reading takes no lock
    children = []

    def fake_run(command: list[str], pass_fds: tuple[int, ...] = (), **_: object) -> subprocess.CompletedProcess:
        assert lock_is_held(run.run_dir)  # the grid holds it while its job runs ...
        # ... and hands it to the job: a child that outlives the grid keeps it
        children.append(subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"], pass_fds=pass_fds))
        (run.run_dir / "summary.json").write_text("{}")
        return subprocess.CompletedProcess(command, 0)

    monkeypatch.setattr(grid.subprocess, "run", fake_run)
    assert grid.run_grid([run], log=print) == {"seed0": True}
    try:
        assert lock_is_held(run.run_dir)
    finally:
        children[0].kill()
        children[0].wait()
    assert not lock_is_held(run.run_dir)  # free once the job is gone


def test_children_get_the_thread_count_and_overrides_are_formatted_once() -> None:
    assert grid.child_env(2)["OMP_NUM_THREADS"] == "2" and grid.child_env(2)["MKL_NUM_THREADS"] == "2"
    assert grid.override("critic.hidden", [128, 128]) == "critic.hidden=[128, 128]"
    assert grid.override("resume", True) == "resume=true" and grid.override("x", None) == "x=null"
    assert grid.hydra_value([{"name": "a", "kind": "random"}]) == "[{name: a, kind: random}]"


GRID_TRAIN = ["algorithm.minibatches=2", "algorithm.epochs=1", "actor.hidden=[16]"]


def tiny_compare(root: Path, mlp_checkpoint: Path | None = None, **kw):
    from marl_vlcm.experiments.compare import CompareConfig, CompareTask
    from marl_vlcm.experiments.compare.config import CompareEnv

    settings = dict(run_dir=str(root), mlp_checkpoint=None if mlp_checkpoint is None else str(mlp_checkpoint),
                    tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], critics=["mlp"],
                    seeds=[0], total_frames=80, frames_per_batch=40, env=CompareEnv(num_envs=2, max_steps=10),
                    eval_episodes=2, eval_points=2, reference_episodes=1, bootstrap_resamples=20,
                    train_overrides=list(GRID_TRAIN))
    return CompareConfig(**{**settings, **kw})


def model_card_checkpoint(path: Path) -> Path:
    """An MLP critic checkpoint with a model card (``README.md``) beside its weights and config."""
    from marl_vlcm.critics.mlp.config import MlpCriticConfig
    from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained

    torch.manual_seed(0)
    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    save_pretrained(path, ObservationValueNet(cfg), cfg, {"note": "untrained"})
    (path / "README.md").write_text("# model card\n")
    return path


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A finished tiny comparison (mlp and mlp-pretrained, seed 0, with evaluation): ``(root, checkpoint)``."""
    from marl_vlcm.experiments import compare, grid

    root = tmp_path_factory.mktemp("grid-faults")
    checkpoint = model_card_checkpoint(root / "mlp-checkpoint")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", in_process)
        compare.run(tiny_compare(root / "run", checkpoint, critics=["mlp", "mlp-pretrained"]))
    return root, checkpoint


def copied(compared: tuple[Path, Path], tmp_path: Path) -> Path:
    shutil.copytree(compared[0] / "run", tmp_path / "run")
    return tmp_path / "run"


def other_code(run_dir: Path) -> None:
    """Make a finished run's code record say that other code made it (as an edit of a module it imported
    would): its train module's digest is no module's of this code."""
    saved = run_dir / "code.json"
    code = json.loads(saved.read_text())
    saved.write_text(json.dumps({**code, "modules": {**code["modules"], "marl_vlcm.jobs.train": "0" * 64}}))


@pytest.mark.faults
def test_compare_reruns_a_run_whose_evaluation_changed(compared, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """the evaluation flipped to sampled actions (``deterministic=False``) with the train metrics of
    iteration 1 unchanged: the replay covers the evaluation, so the run is rerun, not reused."""
    import functools

    from marl_vlcm.algorithms import evaluation
    from marl_vlcm.experiments import compare, grid
    from marl_vlcm.jobs import train as train_job

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    before = json.loads((run_dir / "summary.json").read_text())
    other_code(run_dir)
    monkeypatch.setattr(grid, "run_job", in_process)
    monkeypatch.setattr(train_job, "evaluate", functools.partial(evaluation.evaluate, deterministic=False))
    results = compare.run(tiny_compare(run, checkpoint, replay=True))
    log = (run / "compare.log").read_text()
    assert "its replay differs in eval/" in log and "train/loss_critic" not in log.split("its replay differs in")[1]
    assert json.loads((run_dir.with_name("seed0.stale1") / "summary.json").read_text()) == before  # kept
    after = json.loads((run_dir / "summary.json").read_text())
    assert [p.get("eval/team_return") for p in after["curve"]] != [p.get("eval/team_return") for p in before["curve"]]
    assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["final"] == [after["curve"][-1]["eval/team_return"]]


@pytest.mark.faults
def test_stale_runs_get_numbered_folders_and_are_never_replaced(compared, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """code edited (the run moves aside), then reverted (the new run moves aside): both old runs are
    kept, in ``seed0.stale1`` and ``seed0.stale2``."""
    from marl_vlcm import provenance
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    original = json.loads((run_dir / "summary.json").read_text())
    digests = provenance.package_digests
    train = "marl_vlcm.jobs.train"
    monkeypatch.setattr(grid, "run_job", in_process)
    # the edit of a module the run imported (its digest today is another), with no replay: rerun, the original kept
    imported = provenance.imported_modules
    monkeypatch.setattr(provenance, "package_digests", lambda root=None: {**digests(root), train: "edited"})
    monkeypatch.setattr(provenance, "imported_modules", lambda: {**imported(), train: "edited"})
    compare.run(tiny_compare(run, checkpoint, replay=False))
    assert "code changed (train: marl_vlcm.jobs.train) and no replay check" in (run / "compare.log").read_text()
    monkeypatch.setattr(provenance, "package_digests", digests)
    monkeypatch.setattr(provenance, "imported_modules", imported)
    compare.run(tiny_compare(run, checkpoint, replay=False))  # the revert: rerun, the edited run kept
    code = lambda folder: json.loads((run_dir.with_name(folder) / "code.json").read_text())["modules"][train]  # noqa: E731
    assert json.loads((run_dir.with_name("seed0.stale1") / "summary.json").read_text()) == original
    assert code("seed0.stale1") == code("seed0") == digests()[train] and code("seed0.stale2") == "edited"
    assert not run_dir.with_name("seed0.stale3").exists()


@pytest.mark.faults
def test_a_checkpoint_fingerprint_ignores_its_model_card(compared, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """``evaluate-critic`` rewriting a checkpoint's model card does not make compare rerun its runs;
    a change to its weights or config does."""
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    fingerprint = grid.checkpoint_fingerprint(checkpoint)
    (checkpoint / "README.md").write_text("# model card\n\n| Table II | ... |\n")  # what evaluate-critic writes
    assert grid.checkpoint_fingerprint(checkpoint) == fingerprint
    monkeypatch.setattr(grid, "run_job", lambda *a, **k: pytest.fail("a run was started"))
    compare.run(tiny_compare(run, checkpoint, critics=["mlp", "mlp-pretrained"]))
    assert not list(run.rglob("*.stale*"))
    edited = Path(shutil.copytree(checkpoint, tmp_path / "edited"))
    assert grid.checkpoint_fingerprint(edited) == fingerprint
    config = json.loads((edited / "config.json").read_text())
    (edited / "config.json").write_text(json.dumps({**config, "hidden": [32]}))
    assert grid.checkpoint_fingerprint(edited) != fingerprint
    (edited / "config.json").write_text(json.dumps(config))
    (edited / "model.safetensors").write_bytes((edited / "model.safetensors").read_bytes()[:-4] + b"\0\0\0\0")
    assert grid.checkpoint_fingerprint(edited) != fingerprint


@pytest.mark.faults
def test_a_garbled_summary_is_named_and_the_run_is_not_reused(compared, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """a garbled ``summary.json`` is named and counts as not finished: the run resumes from
    its checkpoint (never "reuse ... finished", never a crash)."""
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    finished = json.loads((run_dir / "summary.json").read_text())
    (run_dir / "summary.json").write_text('{"curve": [{"frames": 40, "train/team_ret')
    started = []
    monkeypatch.setattr(grid, "run_job",
                        lambda job, args, *a, **k: (started.append(args), in_process(job, args, *a)))
    with pytest.raises(SystemExit, match="no run of this grid is finished"):
        compare.run(tiny_compare(run, checkpoint, report_only=True))
    results = compare.run(tiny_compare(run, checkpoint))
    log = (run / "compare.log").read_text()
    assert f"{run_dir / 'summary.json'} is not valid JSON" in log and "counts as not finished" in log
    assert f"reuse {run_dir}" not in log and f"resume {run_dir}" in log
    assert len(started) == 1 and "resume=true" in started[0]
    assert json.loads((run_dir / "summary.json").read_text())["curve"] == finished["curve"]
    assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["seeds"] == [0]


def test_a_setting_added_since_a_run_was_made_reads_as_its_default(jobs: FakeJobs, tmp_path: Path) -> None:
    """A saved record without a key the grid's record now has is reused when the grid asks for that key's
    default, and rerun when it asks for another value."""
    old = {"pretrain": {"model": {"film": False}}}
    run = one_run(tmp_path, record=old)
    assert grid.run_grid([run], log=lambda _: None) == {"seed0": True} and len(jobs.calls) == 1
    defaults = {"pretrain": {"model": {"film": False, "film_obs": False}}}
    logged: list[str] = []
    for film_obs, calls in ((False, 1), (True, 2)):
        run = one_run(tmp_path, record={"pretrain": {"model": {"film": False, "film_obs": film_obs}}})
        run.defaults = defaults
        grid.run_grid([run], log=logged.append)
        assert len(jobs.calls) == calls, logged
    assert "pretrain changed in model.film_obs (False -> True)" in "\n".join(logged)
