"""What the repository may hold: no symlinks, and no checkpoint beside a finished run's summary."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def tracked_files() -> list[tuple[str, str]]:
    """``(mode, path)`` of every file git tracks here; skips outside a git checkout (e.g. an sdist)."""
    if shutil.which("git") is None or not (ROOT / ".git").exists():
        pytest.skip("not a git checkout")
    out = subprocess.run(["git", "ls-files", "-s"], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    return [(line.split()[0], line.split("\t", 1)[1]) for line in out.splitlines()]


def test_no_symlinks_are_tracked() -> None:
    links = [path for mode, path in tracked_files() if mode == "120000"]
    assert not links, f"symlinks committed (they point outside the clone): {links}"


def test_finished_runs_keep_no_checkpoint() -> None:
    """An unfinished long run commits its latest ``checkpoint.pt`` only; a finished one (``summary.json``
    written) keeps its logs and summary, not its weights."""
    paths = {path for _, path in tracked_files()}
    finished = [p for p in paths
                if p.endswith("/checkpoint.pt") and p.replace("checkpoint.pt", "summary.json") in paths]
    stages = [p for p in paths if "/checkpoints/" in p and p.startswith("benchmarks/runs/")]
    assert not finished, f"checkpoints of finished runs committed: {finished}"
    assert not stages, f"stage checkpoints of long runs committed: {stages}"
