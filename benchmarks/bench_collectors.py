"""MAPPO collection frames/s: the local collector against TorchRL's ``RayCollector`` on a 2-node Ray
cluster of this machine (``ray start --head`` plus one worker node, ``local_ray_cluster``).

The same run (``offroad-3ag``, MLP critic, ``--iterations`` iterations of ``--frames`` frames) with 4 envs
in one local ``Collector`` and with 2 remote collectors of 2 envs each (``collector.backend=ray
collector.nodes=2``). Collection frames/s per iteration is ``frames_per_batch / time/collection_s``
(the first iteration, which starts the actors, is reported apart); the training step is the same.

Run: ``PYTHONPATH=. .venv/bin/python benchmarks/bench_collectors.py`` (needs ``marl-vlcm[distributed]``;
writes ``benchmarks/results/collectors.json``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
from pathlib import Path

from marl_vlcm.algorithms.collectors import local_ray_cluster

from common import write_results

ROOT = Path(__file__).resolve().parents[1]


def train(run_dir: Path, frames: int, iterations: int, *extra: str) -> dict:
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1", "RAY_USAGE_STATS_ENABLED": "0"}
    subprocess.run([sys.executable, "-m", "marl_vlcm.cli", "train", "env=offroad-3ag", "critic=mlp",
                    f"total_frames={frames * iterations}", f"frames_per_batch={frames}", "env.max_steps=50",
                    "logger.wandb=false", "eval.episodes=0", f"run_dir={run_dir}", *extra],
                   cwd=ROOT, env=env, check=True, capture_output=True, timeout=1200)
    def column(name: str) -> list[float]:  # the run's CSV log: "frames,value" per iteration
        lines = (run_dir / "csv" / "scalars" / "time" / f"{name}.csv").read_text().split()
        return [float(line.split(",")[1]) for line in lines]

    rates = [frames / seconds for seconds in column("collection_s")]
    return {"first_iteration_collection_fps": round(rates[0], 1),
            "collection_fps_median_after_first": round(statistics.median(rates[1:]), 1),
            "iteration_fps_median_after_first": round(statistics.median(column("fps")[1:]), 1)}


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--frames", type=int, default=800)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--work", default=str(ROOT / "runs" / "bench_collectors"))
    args = parser.parse_args()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)  # CSVLogger appends: start from empty run directories
    results = {"local_4_envs": train(work / "local", args.frames, args.iterations, "env.num_envs=4")}
    with local_ray_cluster(nodes=2, cpus_per_node=1) as address:
        results["ray_2_nodes_x_2_envs"] = train(work / "ray", args.frames, args.iterations, "env.num_envs=2",
                                                "collector.backend=ray", "collector.nodes=2",
                                                f"collector.ray_address={address}")
    for name, figures in results.items():
        print(name, figures)
    results["setup"] = {"env": "offroad-3ag", "frames_per_batch": args.frames, "iterations": args.iterations,
                        "max_steps": 50, "ray_nodes": 2, "cpus_per_node": 1}
    results["command"] = (f"PYTHONPATH=. python benchmarks/bench_collectors.py --frames {args.frames} "
                          f"--iterations {args.iterations}")
    print(write_results("collectors", results))


if __name__ == "__main__":
    main()
