"""Several seeds in one process against one process per seed (``marl-vlcm train seeds=[...]``).

For each K: ``train seeds=[0..K-1]`` (one process) and ``train seed=k`` for each k (K processes, one after the
other), alternating, ``--pairs`` times, each on ``--threads`` threads. The figure is the aggregate frames/s of
the training loops (K x frames over the loop's wall-clock, the runs' ``wall_s``; start-up is reported apart)
and the peak resident memory of the process (``ru_maxrss`` of the child). Writes ``results/seeds.json``.

Also each phase's seconds per seed and iteration (collection, critic values, the PPO update), which show
where the gain comes from and what bounds it.

``OMP_NUM_THREADS=1 python benchmarks/bench_seeds.py --ks 2 4 8 16 --preset offroad`` (quiet machine; also
``--preset rware``).
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from common import write_results

ROOT = Path(__file__).resolve().parents[1]

# preset -> (train overrides, frames per iteration). RWARE's preset trains a GRU actor, which runs do not stack:
# its feed-forward variant is measured.
PRESETS = {"offroad": (["env=offroad-3ag", "preset=offroad"], 19_200),
           "rware": (["env=rware-tiny-2ag", "preset=rware", "actor.rnn=false"], 16_000)}
PHASES = ("collection", "critic", "training")


def run(args: list[str], threads: int) -> tuple[float, float]:
    """A ``marl-vlcm train`` subprocess: its wall-clock (s) and its peak resident memory (MiB)."""
    start = time.perf_counter()
    with tempfile.TemporaryFile() as log:  # a file, not a pipe: the child's progress bars would fill a pipe
        child = subprocess.Popen([sys.executable, "-m", "marl_vlcm.cli", "train", *args], cwd=ROOT,
                                 stdout=log, stderr=log, env={**os.environ, "OMP_NUM_THREADS": str(threads)})
        _, status, usage = os.wait4(child.pid, 0)  # this child's own resource use (its peak memory, KiB)
        wall = time.perf_counter() - start
        if os.waitstatus_to_exitcode(status):
            log.seek(0)
            raise RuntimeError(f"marl-vlcm train {' '.join(args)} failed: {log.read().decode()[-2000:]}")
    return wall, usage.ru_maxrss / 1024


def loop_seconds(run_dir: Path) -> float:
    return json.loads((run_dir / "summary.json").read_text())["wall_s"]


def phase_seconds(run_dir: Path) -> dict[str, float]:
    """A run's mean seconds per iteration in each phase (its ``time/<phase>_s`` log)."""
    out = {}
    for phase in PHASES:
        rows = (run_dir / "csv" / "scalars" / "time" / f"{phase}_s.csv").read_text().split()
        out[phase] = float(np.mean([float(row.split(",")[-1]) for row in rows]))
    return out


def measure(k: int, common: list[str], root: Path, threads: int) -> dict:
    """One pair: K seeds in one process, then K processes of one seed each."""
    shutil.rmtree(root, ignore_errors=True)
    seeds = list(range(k))
    together, peak = run([*common, f"seeds={seeds}".replace(" ", ""), f"run_dir={root}/together/seed${{seed}}"],
                         threads)
    together_loop = loop_seconds(root / "together" / "seed0")
    alone_wall, alone_loop, alone_peak, alone_phases = 0.0, 0.0, 0.0, []
    for seed in seeds:
        wall, peak_one = run([*common, f"seed={seed}", f"run_dir={root}/alone/seed{seed}"], threads)
        alone_wall, alone_loop = alone_wall + wall, alone_loop + loop_seconds(root / "alone" / f"seed{seed}")
        alone_peak = max(alone_peak, peak_one)
        alone_phases.append(phase_seconds(root / "alone" / f"seed{seed}"))
    # per seed and iteration: a stacked iteration's phases serve all K seeds
    together_phases = {phase: s / k for phase, s in phase_seconds(root / "together" / "seed0").items()}
    return {"together_loop_s": together_loop, "together_process_s": together, "alone_loop_s": alone_loop,
            "alone_process_s": alone_wall, "loop_ratio": alone_loop / together_loop,
            "process_ratio": alone_wall / together, "together_peak_mib": peak, "alone_peak_mib": alone_peak,
            "together_phase_s_per_seed": together_phases,
            "alone_phase_s_per_seed": {phase: float(np.mean([p[phase] for p in alone_phases])) for phase in PHASES}}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ks", type=int, nargs="+", default=[2, 4, 8, 16])
    parser.add_argument("--preset", choices=sorted(PRESETS), default="offroad")
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--pairs", type=int, default=2)
    parser.add_argument("--threads", type=int, default=1)
    args = parser.parse_args()
    overrides, per_iteration = PRESETS[args.preset]
    frames = per_iteration * args.iterations
    common = [*overrides, f"total_frames={frames}", "eval.episodes=0", "logger.wandb=false",
              f"threads={args.threads}", "checkpoint_every=1000"]
    out = {"command": " ".join(sys.argv), "preset": args.preset, "frames_per_seed": frames,
           "threads": args.threads, "load_before": os.getloadavg(), "ks": {}}
    for k in args.ks:
        pairs = [measure(k, common, ROOT / "runs" / "bench_seeds" / f"k{k}", args.threads) for _ in range(args.pairs)]
        ratios = [p["loop_ratio"] for p in pairs]
        out["ks"][k] = {"pairs": pairs, "loop_ratio_mean": float(np.mean(ratios)),
                        "aggregate_fps_together": k * frames / float(np.mean([p["together_loop_s"] for p in pairs])),
                        "aggregate_fps_alone": k * frames / float(np.mean([p["alone_loop_s"] for p in pairs])),
                        "peak_mib": max(p["together_peak_mib"] for p in pairs),
                        "alone_peak_mib": max(p["alone_peak_mib"] for p in pairs)}
        split = {side: {phase: float(np.mean([p[f"{side}_phase_s_per_seed"][phase] for p in pairs]))
                        for phase in PHASES} for side in ("together", "alone")}
        out["ks"][k]["phase_s_per_seed"] = split
        print(f"K={k}: {out['ks'][k]['aggregate_fps_together']:.0f} frames/s together, "
              f"{out['ks'][k]['aggregate_fps_alone']:.0f} alone: {np.mean(ratios):.2f}x (pairs "
              f"{[round(r, 2) for r in ratios]}), peak {out['ks'][k]['peak_mib']:.0f} MiB (one seed "
              f"{out['ks'][k]['alone_peak_mib']:.0f}); s per seed-iteration together/alone: "
              + ", ".join(f"{ph} {split['together'][ph]:.2f}/{split['alone'][ph]:.2f}" for ph in PHASES), flush=True)
    out["load_after"] = os.getloadavg()
    print(f"wrote {write_results(f'seeds_{args.preset}', out)}")


if __name__ == "__main__":
    main()
