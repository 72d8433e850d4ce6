"""What ``precision=bf16`` buys or costs in MAPPO, against the default fp32, on this CPU.

Runs ``marl-vlcm train env=offroad-3ag critic=mlp preset=offroad total_frames=F`` (a subprocess each,
pinned to one core, one thread) in fp32 and in bf16, alternating pair by pair, and reads each run's loop
frames/s (``train_fps`` of its ``summary.json``: collection, critic and training time, not start-up or
evaluation). Two modes:

* ``native``: the CPU as it is (bf16 is native where it has AVX512-BF16 or AMX);
* ``emulated``: torch's kernels capped at AVX2 (``ATEN_CPU_CAPABILITY=avx2 ONEDNN_MAX_CPU_ISA=AVX2``), which
  is how bf16 runs on a CPU without native bf16; fp32 under the same cap is its baseline.

Run: ``.venv/bin/python benchmarks/bench_precision.py [--pairs 4] [--frames 38400] [--modes native emulated]``
(writes ``benchmarks/results/precision.json``). Quote it from a quiet machine: the load average is recorded.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
EMULATED = {"ATEN_CPU_CAPABILITY": "avx2", "ONEDNN_MAX_CPU_ISA": "AVX2"}
TRAIN = ["train", "env=offroad-3ag", "critic=mlp", "preset=offroad", "eval.episodes=0", "logger.wandb=false",
         "threads=1"]


def loop_fps(precision: str, frames: int, mode: str, work: Path) -> float:
    """One run's loop frames/s."""
    run_dir = work / f"{mode}-{precision}"
    shutil.rmtree(run_dir, ignore_errors=True)
    env = {**os.environ, "OMP_NUM_THREADS": "1", **(EMULATED if mode == "emulated" else {})}
    pin = ["taskset", "-c", "0"] if shutil.which("taskset") else []
    subprocess.run([*pin, sys.executable, "-m", "marl_vlcm.cli", *TRAIN, f"total_frames={frames}",
                    f"precision={precision}", f"run_dir={run_dir}"], cwd=ROOT, env=env, check=True,
                   capture_output=True)
    return json.loads((run_dir / "summary.json").read_text())["train_fps"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--pairs", type=int, default=4, help="fp32/bf16 pairs per mode")
    parser.add_argument("--frames", type=int, default=38_400, help="frames per run (preset=offroad: 19,200 a batch)")
    parser.add_argument("--modes", nargs="+", default=["native", "emulated"], choices=["native", "emulated"])
    args = parser.parse_args()
    results = {"command": " ".join(["marl-vlcm", *TRAIN, f"total_frames={args.frames}", "precision=P"]),
               "pinned": "one core (taskset -c 0), OMP_NUM_THREADS=1", "modes": {}}
    with tempfile.TemporaryDirectory() as tmp:
        for mode in args.modes:
            pairs = []
            for i in range(args.pairs):
                fp32, bf16 = loop_fps("fp32", args.frames, mode, Path(tmp)), loop_fps("bf16", args.frames, mode,
                                                                                       Path(tmp))
                pairs.append({"fp32_fps": fp32, "bf16_fps": bf16, "bf16_over_fp32": bf16 / fp32})
                print(f"[{mode}] pair {i}: fp32 {fp32:.0f} frames/s, bf16 {bf16:.0f} frames/s "
                      f"({bf16 / fp32:.2f}x)", flush=True)
            results["modes"][mode] = {
                "env": EMULATED if mode == "emulated" else {}, "pairs": pairs,
                "fp32_fps_median": statistics.median(p["fp32_fps"] for p in pairs),
                "bf16_fps_median": statistics.median(p["bf16_fps"] for p in pairs),
                "bf16_over_fp32_median": statistics.median(p["bf16_over_fp32"] for p in pairs)}
    path = write_results("precision", results)
    for mode, r in results["modes"].items():
        print(f"{mode}: fp32 {r['fp32_fps_median']:.0f}, bf16 {r['bf16_fps_median']:.0f} frames/s, "
              f"bf16/fp32 {r['bf16_over_fp32_median']:.2f}x (median of {len(r['pairs'])} pairs)")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
