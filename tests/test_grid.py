"""The grid runner (:mod:`marl_vlcm.grid`): its reuse rule case by case with a stand-in job (no training), what
a code edit does to a run's code scope, and the thread count of its children."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from marl_vlcm import grid


class FakeJobs:
    """Stands in for ``grid.run_job``: each call writes its step's done file (and records the call)."""

    def __init__(self, fail: set[str] = frozenset()) -> None:
        self.calls: list[list[str]] = []
        self.fail = fail

    def __call__(self, job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False,
                 **_: object) -> None:
        self.calls.append(args)
        run_dir = Path(next(a for a in args if a.startswith("run_dir=")).split("=", 1)[1])
        if run_dir.name in self.fail:
            raise RuntimeError(f"marl-vlcm {job} failed; see {log}")
        (run_dir / "summary.json").write_text(json.dumps({"args": args}))


def one_run(root: Path, name: str = "seed0", record: dict | None = None, replay=None) -> grid.GridRun:
    run_dir = root / name
    step = grid.Step("train", [f"run_dir={run_dir}", "seed=0"], run_dir / "summary.json", run_dir / "train.log",
                     run_dir / "checkpoint.pt")
    return grid.GridRun(name, run_dir, [step], record, replay)


RECORD = {"args": ["seed=0"], "code": {"version": "1", "scoped_sha256": "a"}, "checkpoints": {}}


@pytest.fixture
def jobs(monkeypatch: pytest.MonkeyPatch) -> FakeJobs:
    fake = FakeJobs()
    monkeypatch.setattr(grid, "run_job", fake)
    return fake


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


def test_a_run_of_other_code_is_reused_only_when_its_replay_reproduces_it(jobs: FakeJobs, tmp_path: Path) -> None:
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=print)
    edited = {**RECORD, "code": {"version": "1", "scoped_sha256": "b"}}
    replays: list[str] = []
    same = one_run(tmp_path, record=edited, replay=lambda run: replays.append(run.name) or [])
    assert grid.run_grid([same], report_only=True, log=print) == {"seed0": False} and replays == []
    grid.run_grid([same], log=print)
    saved = json.loads((tmp_path / "seed0" / "grid_run.json").read_text())
    assert replays == ["seed0"] and saved["code"] == edited["code"] and saved["replayed"][0]["code"] == RECORD["code"]
    assert len(jobs.calls) == 1  # reused
    again = {**RECORD, "code": {"version": "1", "scoped_sha256": "c"}}
    logged: list[str] = []
    grid.run_grid([one_run(tmp_path, record=again, replay=lambda run: ["eval/team_return"])], log=logged.append)
    assert "its replay differs in eval/team_return" in logged[-1] and (tmp_path / "seed0.stale1").is_dir()
    assert len(jobs.calls) == 2
    # no replay check: a code change reruns
    grid.run_grid([one_run(tmp_path, record=RECORD)], log=logged.append)
    assert len(jobs.calls) == 3 and (tmp_path / "seed0.stale2").is_dir()


def test_runs_without_a_record_are_reused_when_finished_and_resumed_otherwise(jobs: FakeJobs, tmp_path: Path) -> None:
    grid.run_grid([one_run(tmp_path)], log=print)
    grid.run_grid([one_run(tmp_path)], log=print)
    assert len(jobs.calls) == 1 and not (tmp_path / "seed0" / "grid_run.json").exists()
    (tmp_path / "seed0" / "summary.json").unlink()
    (tmp_path / "seed0" / "checkpoint.pt").write_bytes(b"state")
    grid.run_grid([one_run(tmp_path)], log=print)
    assert jobs.calls[-1][-1] == "resume=true"


def test_a_failed_run_starts_no_other_and_the_grid_checks_its_runs(monkeypatch: pytest.MonkeyPatch,
                                                                   tmp_path: Path) -> None:
    fake = FakeJobs(fail={"seed0"})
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


def test_a_code_edit_changes_the_scope_of_the_runs_it_can_affect_only(tmp_path: Path) -> None:
    package = tmp_path / "pkg"
    files = {"jobs/train.py": "train", "jobs/collect.py": "collect", "critics/mlp/model.py": "mlp",
             "critics/vlcm/critic.py": "vlcm", "envs/rware/batch.py": "rware", "algorithms/mappo.py": "mappo",
             "stats.py": "stats", "conf/preset/rware.yaml": "a: 1"}
    for relative, text in files.items():
        (package / relative).parent.mkdir(parents=True, exist_ok=True)
        (package / relative).write_text(text)
    args = ["env=offroad-3ag", "critic=mlp"]
    before = grid.code_scope(args, package=package)
    for relative in ("jobs/collect.py", "critics/vlcm/critic.py", "envs/rware/batch.py", "stats.py",
                     "conf/preset/rware.yaml"):  # out of this run's scope, or reporting only
        (package / relative).write_text("edited")
        assert grid.code_scope(args, package=package) == before, relative
    for relative in ("jobs/train.py", "critics/mlp/model.py", "algorithms/mappo.py"):
        (package / relative).write_text("edited " + relative)
        after = grid.code_scope(args, package=package)
        assert after != before, relative
        before = after


def test_children_get_the_thread_count_and_overrides_are_formatted_once() -> None:
    assert grid.child_env(2)["OMP_NUM_THREADS"] == "2" and grid.child_env(2)["MKL_NUM_THREADS"] == "2"
    assert grid.override("critic.hidden", [128, 128]) == "critic.hidden=[128, 128]"
    assert grid.override("resume", True) == "resume=true" and grid.override("x", None) == "x=null"
    assert grid.hydra_value([{"name": "a", "kind": "random"}]) == "[{name: a, kind: random}]"
