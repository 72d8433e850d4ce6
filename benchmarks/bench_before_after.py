"""Frames/s of ``marl-vlcm train`` before and after a change, side by side: a baseline commit against this checkout.

For every seed the baseline (commit ``--baseline-ref``, exported with ``git archive``) and this checkout run
the same ``marl-vlcm train`` overrides one after the other, so that machine noise hits both alike. Reported:
``train_fps`` (frames / (collection + critic + training time)) as mean ± std over seeds, the median of the
per-iteration frames/s, the ratio per seed, and Welch's test on the last iteration's team return.

Run: ``python benchmarks/bench_before_after.py --baseline-ref REF --name NAME [--seeds 0 1 2] [--threads N]
[--ours override ...] -- override ...``,
e.g. ``python benchmarks/bench_before_after.py --baseline-ref e58c24f --name before_after_offroad
env=offroad-3ag preset=offroad total_frames=57600 eval.episodes=0``; writes ``benchmarks/results/<NAME>.json``
(with the load average before and after the runs).
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench_benchmarl import REPO, RUNS, export_baseline, iteration_fps, mean_std, ours_python, return_test, thread_env
from common import write_results


def run_train(source: Path, overrides: list[str], seed: int, run_dir: Path, threads: int | None) -> dict:
    """One ``marl-vlcm train`` run of the code under ``source``; its summary."""
    cmd = [ours_python(), "-m", "marl_vlcm.cli", "train", *overrides, f"seed={seed}", f"run_dir={run_dir}",
           "logger.wandb=false"]
    log = run_dir.with_suffix(".log")
    run_dir.parent.mkdir(parents=True, exist_ok=True)
    with log.open("w") as f:
        done = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, cwd=source,
                              env={**thread_env(threads), "PYTHONPATH": str(source)})
    if done.returncode != 0:
        raise SystemExit(f"`{' '.join(cmd)}` exited with {done.returncode}; see {log}")
    summary = json.loads((run_dir / "summary.json").read_text())
    return {"seed": seed, "train_fps": summary["train_fps"], "fps": summary["fps"], "frames": summary["frames"],
            "iteration_fps": iteration_fps(summary), "final_team_return": summary["final_team_return"]}


def returns_test(runs: dict[str, list[dict]]) -> dict | None:
    """Welch's test on the last iteration's return; ``None`` when a run ended no episode (its return is null)."""
    if any(r["final_team_return"] is None for rs in runs.values() for r in rs):
        return None
    return return_test(runs["baseline"], runs["ours"])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="+", help="marl-vlcm train overrides")
    parser.add_argument("--baseline-ref", required=True)
    parser.add_argument("--name", required=True, help="results file name")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--threads", type=int, default=None, help="OMP_NUM_THREADS of every run")
    parser.add_argument("--ours", nargs="*", default=[],
                        help="overrides for this checkout only (options the baseline does not have)")
    args = parser.parse_args()

    runs_dir = RUNS / f"{args.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    commit = subprocess.run(["git", "-C", str(REPO), "rev-parse", args.baseline_ref], capture_output=True,
                            text=True, check=True).stdout.strip()
    sources = {"baseline": export_baseline(commit, runs_dir / "baseline_src"), "ours": REPO}
    runs: dict[str, list[dict]] = {name: [] for name in sources}
    load_before = list(os.getloadavg())
    for seed in args.seeds:
        for name, source in sources.items():
            overrides = args.overrides + (args.ours if name == "ours" else [])
            r = run_train(source, overrides, seed, runs_dir / f"{name}_seed{seed}", args.threads)
            runs[name].append(r)
            print(f"[{name}] seed {seed}: {r['train_fps']:.0f} frames/s, per iteration "
                  f"{[round(f) for f in r['iteration_fps']]}, return {r['final_team_return']}", flush=True)
    summary = {name: {"train_fps": mean_std([r["train_fps"] for r in rs]),
                      "iteration_fps_median": statistics.median(f for r in rs for f in r["iteration_fps"]),
                      "final_team_return": mean_std([r["final_team_return"] for r in rs
                                                     if r["final_team_return"] is not None])}
               for name, rs in runs.items()}
    per_seed = [o["train_fps"] / b["train_fps"] for b, o in zip(runs["baseline"], runs["ours"])]
    results = {"command": "python benchmarks/bench_before_after.py " + " ".join(sys.argv[1:]),
               "load_average_1_5_15_min_before_after": [load_before, list(os.getloadavg())],
               "overrides": args.overrides, "baseline_commit": commit, "seeds": args.seeds, "runs": runs,
               "summary": summary,
               "ratio": {"train_fps": summary["ours"]["train_fps"]["mean"] / summary["baseline"]["train_fps"]["mean"],
                         "train_fps_per_seed": per_seed,
                         "iteration_fps_median": summary["ours"]["iteration_fps_median"]
                         / summary["baseline"]["iteration_fps_median"]},
               "return_test": returns_test(runs)}
    path = write_results(args.name, results)
    ratio, test = results["ratio"], results["return_test"]
    print("\n| code | frames/s (mean ± std over seeds) | median per iteration | return, last iteration |\n"
          "|---|---|---|---|")
    for name, s in summary.items():
        print(f"| {name} | {s['train_fps']['mean']:.0f} ± {s['train_fps']['std']:.0f} | "
              f"{s['iteration_fps_median']:.0f} | {s['final_team_return']['mean']:.3f} ± "
              f"{s['final_team_return']['std']:.3f} |")
    print(f"\nours / baseline: {ratio['train_fps']:.2f}x (per seed {min(per_seed):.2f}-{max(per_seed):.2f}x, "
          f"median per iteration {ratio['iteration_fps_median']:.2f}x)")
    if test:
        print(f"return difference {test['difference']:+.3f} (SE {test['standard_error']:.3f}, "
              f"Welch p={test['welch_p']:.2f}): "
              + ("not testable with one seed a side" if test["no_worse_beyond_noise"] is None else
                 f"{'no worse' if test['no_worse_beyond_noise'] else 'WORSE'} beyond seed noise (difference >= -2 SE)"))
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
