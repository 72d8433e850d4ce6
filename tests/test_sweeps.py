"""Sweeps through Hydra's submitit launcher (``marl-vlcm[sweeps]``), with its local executor."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from conftest import TINY_TRAIN

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env=offroad-3ag", *TINY_TRAIN, "eval.episodes=0"]


@pytest.mark.slow
def test_multirun_on_the_submitit_local_launcher(tmp_path: Path) -> None:
    """``marl-vlcm train -m hydra/launcher=submitit_local seed=0,1``: one submitit job per run, each
    writing its own run directory, and submitit's logs in the sweep directory."""
    pytest.importorskip("hydra_plugins.hydra_submitit_launcher")
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-m", "marl_vlcm.cli", "train", "-m", "hydra/launcher=submitit_local",
                             "hydra.launcher.timeout_min=10", "hydra.launcher.cpus_per_task=1", "seed=0,1",
                             f"run_dir={tmp_path}/sweep/seed${{seed}}", *TINY],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr[-3000:]
    for seed in (0, 1):
        summary = json.loads((tmp_path / "sweep" / f"seed{seed}" / "summary.json").read_text())
        assert summary["frames"] == 160
    logs = list((tmp_path / "runs" / "sweeps").rglob("*_log.out"))
    assert len(logs) == 2  # submitit ran each run as its own job
