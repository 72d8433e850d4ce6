"""``marl-vlcm keep-runs`` (:mod:`marl_vlcm.experiments.keep_runs`): what the readers of a grid's run folders
read, copied to a tracked folder."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from marl_vlcm import cli
from marl_vlcm.experiments import grid, keep_runs


def keep(src: Path, dst: Path, **settings) -> dict[str, list[str]]:
    """``marl-vlcm keep-runs src=SRC dst=DST`` with ``settings``, in this process; its report."""
    return keep_runs.run(keep_runs.KeepRunsConfig(src=str(src), dst=str(dst), **settings))


def make_run(run: Path, files: list[str]) -> None:
    for name in files:
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        record = name in keep_runs.RECORDS  # a run record: JSON naming a checkout path
        (run / name).write_text(json.dumps({"data": f"{grid.CHECKOUT}/runs/data"}) if record else name)


def files_under(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*") if p.is_file())


# what a finished pretrain-and-evaluate run of the critic protocol writes
PROTOCOL_RUN = ["protocol.json", "summary.json", "config.yaml", "overrides.yaml", "run.log", "losses.png",
                "checkpoint/model.safetensors", "checkpoint/config.json", "csv/scalars/time/s_per_step.csv",
                "csv/scalars/loss/value.csv", "csv/texts/hparams0.txt", "evaluation/evaluation.json",
                "evaluation/predictions.csv", "evaluation/prompt_swap.csv", "evaluation/table.md",
                "evaluation/values.png", "evaluation/config.yaml", "evaluation/overrides.yaml"]


def test_finished_runs_keep_what_the_readers_read_and_unfinished_ones_what_their_resume_reads(tmp_path: Path) -> None:
    src, dst = tmp_path / "runs", tmp_path / "kept"
    make_run(src / "a" / "seed0", ["protocol.json", "run.log", "trainer_state.pt", "checkpoint/model.safetensors",
                                   "csv/scalars/lr.csv"])  # killed mid-pretraining: its log is read by nobody
    make_run(src / "b" / "seed0", ["summary.json", "config.yaml", "overrides.yaml", "compare_run.json", "train.log",
                                   "curve.png", "checkpoint.pt", "checkpoints/frames_1.pt", "csv/scalars/frames.csv",
                                   "csv/scalars/train/team_return.csv"])
    make_run(src, ["references.json"])
    report = keep(src, dst)
    assert report == {"finished": ["b/seed0"], "unfinished": ["a/seed0"]}
    assert files_under(dst) == ["a/seed0/checkpoint/model.safetensors", "a/seed0/csv/scalars/lr.csv",
                                "a/seed0/protocol.json", "a/seed0/trainer_state.pt",
                                "b/seed0/compare_run.json", "b/seed0/config.yaml", "b/seed0/summary.json",
                                "references.json"]
    assert json.loads((dst / "a/seed0/protocol.json").read_text()) == {"data": "<checkout>/runs/data"}
    # logs: the CSV logs a reader reads (rware-curves' returns)
    keep(src, tmp_path / "curves", logs=["train/team_return"])
    assert (tmp_path / "curves/b/seed0/csv/scalars/train/team_return.csv").is_file()
    assert not (tmp_path / "curves/b/seed0/csv/scalars/frames.csv").exists()
    # the killed run finishes (its evaluation too): the next copy drops what it kept before and the rules do not
    make_run(src / "a" / "seed0", PROTOCOL_RUN)
    done = ["summary.json", "evaluation/evaluation.json"]
    assert keep(src, dst, done=done)["finished"] == ["a/seed0"]
    assert files_under(dst / "a/seed0") == ["config.yaml", "csv/scalars/time/s_per_step.csv",
                                            "evaluation/evaluation.json", "evaluation/predictions.csv.gz",
                                            "evaluation/prompt_swap.csv.gz", "protocol.json", "summary.json"]
    # the large tables are kept gzipped, and read back as they were
    from marl_vlcm.io import read_text

    kept = dst / "a/seed0/evaluation/prompt_swap.csv"
    assert read_text(kept) == (src / "a/seed0/evaluation/prompt_swap.csv").read_text()
    # models keeps a finished pretraining run's model, the critic a later grid loads (of the matching runs)
    keep(src, dst, done=done, models=["b/*"])
    assert not (dst / "a/seed0/checkpoint").exists()
    keep(src, dst, done=done, models=[])
    assert files_under(dst / "a/seed0/checkpoint") == ["config.json", "model.safetensors"]
    assert not (dst / "a/seed0/trainer_state.pt").exists()
    # and a copy without models drops it again
    keep(src, dst, done=done)
    assert not (dst / "a/seed0/checkpoint").exists()
    # skip: a file of the rules that no reader of this grid reads (the language ablations' predictions.csv)
    keep(src, dst, done=done, skip=["evaluation/predictions.csv"])
    assert not (dst / "a/seed0/evaluation/predictions.csv.gz").exists()
    assert (dst / "a/seed0/evaluation/prompt_swap.csv.gz").is_file()


def test_the_models_a_grid_loads_are_kept(tmp_path: Path) -> None:
    """``loaded_by``: the models that the grid records under a folder load (``critic.checkpoint=`` of their
    arguments; a relative path or ``<checkout>/...`` lies in the checkout), and no other."""
    src, dst, records = tmp_path / "runs", tmp_path / "kept", tmp_path / "compare"
    for name in ("vlcm-seed0", "vlcm-seed1", "mlp-seed0"):
        make_run(src / name, ["summary.json", "checkpoint/config.json", "checkpoint/model.safetensors"])
    args = [["critic=vlcm", f"critic.checkpoint={src / 'vlcm-seed1' / 'checkpoint'}"],
            ["critic=mlp", "critic.checkpoint=runs/elsewhere/mlp-seed0/checkpoint"]]  # another folder's
    for i, a in enumerate(args):
        (records / f"seed{i}").mkdir(parents=True)
        (records / f"seed{i}" / "compare_run.json").write_text(json.dumps({"args": a}))
    keep(src, dst, loaded_by=[str(records)])
    assert files_under(dst) == ["mlp-seed0/summary.json", "vlcm-seed0/summary.json",
                                "vlcm-seed1/checkpoint/config.json", "vlcm-seed1/checkpoint/model.safetensors",
                                "vlcm-seed1/summary.json"]
    assert keep_runs.checkpoint_path("<checkout>/runs/x/checkpoint") == grid.CHECKOUT / "runs/x/checkpoint"
    assert keep_runs.checkpoint_path("runs/x/checkpoint") == grid.CHECKOUT / "runs/x/checkpoint"


def test_a_destination_inside_the_source_is_refused(tmp_path: Path) -> None:
    (tmp_path / "runs").mkdir()
    with pytest.raises(SystemExit, match="inside it"):  # on the command line, before the CLI writes anything
        cli.main(["keep-runs", f"src={tmp_path / 'runs'}", f"dst={tmp_path / 'runs' / 'kept'}"])
    with pytest.raises(SystemExit, match="not a folder"):
        keep(tmp_path / "runs", tmp_path / "kept", loaded_by=[str(tmp_path / "none")])
    assert not (tmp_path / "runs" / "kept").exists() and not (tmp_path / "kept").exists()


def test_a_pretraining_summary_keeps_every_25th_step_of_its_history(tmp_path: Path) -> None:
    history = [{"step": i + 1, "loss/value": 1.0 / (i + 1)} for i in range(1000)]
    make_run(tmp_path / "runs" / "r", ["config.yaml"])
    (tmp_path / "runs" / "r" / "summary.json").write_text(json.dumps({"steps": 1000, "history": history}, indent=1))
    keep(tmp_path / "runs", tmp_path / "kept")
    summary = json.loads((tmp_path / "kept" / "r" / "summary.json").read_text())
    assert [row["step"] for row in summary["history"]] == [1, *range(25, 1001, 25)]
    assert summary["history_every"] == 25 and summary["steps"] == 1000
