"""Atomic writes (:mod:`marl_vlcm.io`): a restarted job removes the temp files a killed one left."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from marl_vlcm import cli

from conftest import COLLECT, LEVELS, TRAIN, copy_dataset


@pytest.mark.faults
def test_restart_removes_stale_temp_files(dataset: Path, trained: Path, tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # a pid that is gone
    out = copy_dataset(dataset, tmp_path / "data")
    stale = [out / f".shard-00003.tar.tmp{dead}.tar", out / f".shard-00001.json.tmp{dead}.json"]
    run_dir = Path(shutil.copytree(trained, tmp_path / "run"))
    stale += [run_dir / f".checkpoint.pt.tmp{dead}.pt"]
    live = run_dir / f".checkpoint.pt.tmp{os.getppid()}.pt"  # a writer still running: left alone
    for path in [*stale, live]:
        path.write_bytes(b"half a file")
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=0", *LEVELS])
    cli.main([*TRAIN, f"run_dir={run_dir}", "total_frames=160", "resume=true"])
    assert [p for p in stale if p.exists()] == [] and live.exists()
