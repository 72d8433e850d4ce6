"""Cost of the on-policy value-quality metrics (``marl_vlcm.algorithms.value_quality``) beside a MAPPO iteration.

1. ``value_quality`` alone on batches of the presets' shapes (offroad: 128 envs x 150 steps x 3 agents;
   rware: 32 envs x 500 steps x 2 agents), median of 10 calls;
2. one ``marl-vlcm train env=offroad-3ag preset=offroad`` run of 2 iterations: its logged
   ``time/value_quality_s`` against ``time/iteration_s`` (second iteration), measured in the same run.

Run: ``.venv/bin/python benchmarks/bench_value_quality.py`` (writes ``benchmarks/results/value_quality.json``).
"""

from __future__ import annotations

import csv
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
from tensordict import TensorDict

from marl_vlcm.algorithms.value_quality import value_quality

from common import write_results


def synthetic(envs: int, steps: int, agents: int, episode: int) -> TensorDict:
    gen = torch.Generator().manual_seed(0)
    done = torch.zeros(envs, steps, 1, dtype=torch.bool)
    done[:, episode - 1::episode] = True
    return TensorDict({("agents", "state_value"): torch.randn(envs, steps, agents, 1, generator=gen),
                       ("next", "agents", "reward"): torch.randn(envs, steps, agents, 1, generator=gen),
                       ("next", "done"): done}, batch_size=[envs, steps])


def timed(batch: TensorDict, repeats: int = 10) -> float:
    value_quality(batch, 0.99)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        value_quality(batch, 0.99)
        times.append(time.perf_counter() - start)
    return statistics.median(times)


def read_csv(path: Path) -> list[float]:
    with open(path) as handle:
        return [float(row[1]) for row in csv.reader(handle)]


def main() -> None:
    results: dict = {"synthetic_s": {
        "offroad 128x150x3": timed(synthetic(128, 150, 3, 100)),
        "rware 32x500x2": timed(synthetic(32, 500, 2, 500))}}
    with tempfile.TemporaryDirectory() as tmp:
        command = [sys.executable, "-m", "marl_vlcm.cli", "train", "env=offroad-3ag", "preset=offroad",
                   "total_frames=38400", "eval.episodes=0", f"run_dir={tmp}/run"]
        subprocess.run(command, check=True, capture_output=True)
        scalars = Path(tmp) / "run" / "csv" / "scalars" / "time"
        quality, iteration = read_csv(scalars / "value_quality_s.csv"), read_csv(scalars / "iteration_s.csv")
    results["train_offroad_preset"] = {"command": "marl-vlcm " + " ".join(command[3:-1]),
                                       "value_quality_s": quality, "iteration_s": iteration,
                                       "fraction_of_iteration": quality[-1] / iteration[-1]}
    path = write_results("value_quality", results)
    print(results, path)


if __name__ == "__main__":
    main()
