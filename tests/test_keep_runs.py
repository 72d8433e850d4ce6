"""``tools/keep_runs.py``: what a fresh clone needs of a grid's run folders, copied to a tracked folder."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import pytest

from marl_vlcm import grid

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("keep_runs", ROOT / "tools" / "keep_runs.py")
keep_runs = importlib.util.module_from_spec(spec)
spec.loader.exec_module(keep_runs)


def make_run(run: Path, files: list[str]) -> None:
    for name in files:
        (run / name).parent.mkdir(parents=True, exist_ok=True)
        (run / name).write_text(json.dumps({"data": f"{grid.CHECKOUT}/runs/data"}) if name == "protocol.json" else name)


def test_finished_runs_keep_logs_and_unfinished_ones_their_resume_state(tmp_path: Path) -> None:
    src, dst = tmp_path / "runs", tmp_path / "kept"
    make_run(src / "a" / "seed0", ["protocol.json", "run.log", "trainer_state.pt", "checkpoint/model.safetensors",
                                   "csv/scalars/lr.csv"])  # killed mid-pretraining
    make_run(src / "b" / "seed0", ["summary.json", "checkpoint.pt", "checkpoints/frames_1.pt", "csv/x.csv"])
    report = keep_runs.main([str(src), str(dst)])
    assert report == {"finished": ["b/seed0"], "unfinished": ["a/seed0"]}
    kept = sorted(str(p.relative_to(dst)) for p in dst.rglob("*") if p.is_file())
    assert kept == ["a/seed0/checkpoint/model.safetensors", "a/seed0/csv/scalars/lr.csv", "a/seed0/protocol.json",
                    "a/seed0/run.log", "a/seed0/trainer_state.pt", "b/seed0/csv/x.csv", "b/seed0/summary.json"]
    assert json.loads((dst / "a/seed0/protocol.json").read_text()) == {"data": "<checkout>/runs/data"}
    # the killed run finishes (its evaluation too): the next copy drops the resume state it kept before
    make_run(src / "a" / "seed0", ["summary.json", "evaluation/evaluation.json"])
    done = ["summary.json", "evaluation/evaluation.json"]
    assert keep_runs.main([str(src), str(dst), "--done", *done])["finished"] == ["a/seed0"]
    assert not (dst / "a/seed0/trainer_state.pt").exists() and not (dst / "a/seed0/checkpoint").exists()
    assert (dst / "a/seed0/evaluation/evaluation.json").is_file()
    # --models keeps a finished pretraining run's model, the critic a later grid loads (of the matching runs)
    keep_runs.main([str(src), str(dst), "--done", *done, "--models", "b/*"])
    assert not (dst / "a/seed0/checkpoint").exists()
    keep_runs.main([str(src), str(dst), "--done", *done, "--models"])
    assert (dst / "a/seed0/checkpoint/model.safetensors").is_file() and not (dst / "a/seed0/trainer_state.pt").exists()


def test_a_destination_inside_the_source_is_refused(tmp_path: Path) -> None:
    (tmp_path / "runs").mkdir()
    with pytest.raises(SystemExit, match="inside it"):
        keep_runs.main([str(tmp_path / "runs"), str(tmp_path / "runs" / "kept")])
