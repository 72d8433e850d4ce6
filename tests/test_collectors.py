"""``collector.backend``: the local collectors and TorchRL's ``RayCollector`` on a Ray cluster of this machine."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.jobs.train import validate
from marl_vlcm.jobs.train_config import CollectorConfig, EnvConfig, TrainConfig

from conftest import TINY_TRAIN

ROOT = Path(__file__).resolve().parents[1]
TINY = ["env=offroad-3ag", "critic=mlp", *(a for a in TINY_TRAIN if not a.startswith("env.num_envs")),
        "eval.episodes=0"]


@pytest.mark.parametrize(("collector", "match"), [
    (CollectorConfig(backend="slurm"), r"collector.backend='slurm' is invalid; valid backends: local, ray"),
    (CollectorConfig(backend="ray", nodes=0), r"collector.nodes=0 is invalid"),
    (CollectorConfig(backend="ray", nodes=2, workers=2), r"collector.workers=2 is invalid with collector.backend=ray"),
    (CollectorConfig(backend="ray", nodes=3), r"a multiple of env.num_envs \* collector.nodes = 6"),
])
def test_bad_collector_config_names_the_key(collector: CollectorConfig, match: str) -> None:
    cfg = TrainConfig(env=EnvConfig(name="offroad-3ag", num_envs=2), critic=MlpCriticConfig(), collector=collector,
                      frames_per_batch=80, total_frames=160)
    with pytest.raises(ValueError, match=match):
        validate(cfg)


def train(run_dir: Path, *extra: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    result = subprocess.run([sys.executable, "-m", "marl_vlcm.cli", "train", *TINY, f"run_dir={run_dir}", *extra],
                            cwd=ROOT, env=env, capture_output=True, text=True, timeout=400)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads((run_dir / "summary.json").read_text())


@pytest.mark.slow
def test_ray_collector_on_a_two_node_local_cluster_matches_the_local_results_api(tmp_path: Path) -> None:
    """``ray start --head`` plus one worker node on this machine; 2 remote collectors of 2 envs each give
    the batches 4 local envs give, with the same summary, curve keys and CSV logs."""
    pytest.importorskip("ray")
    from marl_vlcm.algorithms.collectors import local_ray_cluster

    local = train(tmp_path / "local", "env.num_envs=4")
    with local_ray_cluster(nodes=2, cpus_per_node=1) as address:
        remote = train(tmp_path / "ray", "env.num_envs=2", "collector.backend=ray", "collector.nodes=2",
                       f"collector.ray_address={address}")
    assert remote["frames"] == local["frames"] == 160
    assert set(remote["curve"][-1]) == set(local["curve"][-1])
    assert "train/team_return" in remote["curve"][-1]
    csvs = {p.relative_to(tmp_path / "local" / "csv") for p in (tmp_path / "local" / "csv").rglob("*.csv")}
    assert csvs == {p.relative_to(tmp_path / "ray" / "csv") for p in (tmp_path / "ray" / "csv").rglob("*.csv")}
