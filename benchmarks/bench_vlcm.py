"""Tiny MA-VLCM on this CPU: pretrain on the ID split, evaluate value estimation ID and OOD (Table II).

Data (collected when missing, ``marl-vlcm collect``, default five levels, 64 px): ``split=id seed=0``
(train, 200 episodes per world), ``split=id seed=1`` (ID test), ``split=id seed=3`` (conformal calibration),
``split=ood seed=2`` (OOD test), 20 episodes per world each. Then ``marl-vlcm pretrain`` (tiny backbone,
causal clips, H=32, effective batch 32) for at most ``--minutes`` and ``marl-vlcm evaluate-critic`` on 100
clips per world: Spearman, MSE and PICP (against the nominal 90%) per world.

Run: ``.venv/bin/python benchmarks/bench_vlcm.py [--adapters none|lora] [--steps 600] [--minutes 30]``; the README
figures: ``--adapters lora --steps 2400 --minutes 28 --tag mc-lr1e-3-norm --extra data.clip.clips_per_episode=32
target=mc data.clip.bootstrap=false lr=1e-3``
(writes ``benchmarks/results/vlcm_tiny_<adapters>[_<tag>].json``; ``--tag`` keeps variants apart, in
``runs/vlcm/tiny-<adapters>[-<tag>]``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

from marl_vlcm import cli

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
DATA = {"train": ("id", 0, 200), "test": ("id", 1, 20), "calib": ("id", 3, 20), "ood": ("ood", 2, 20)}


def ensure_data(root: Path) -> dict[str, Path]:
    dirs = {}
    for name, (split, seed, episodes) in DATA.items():
        out = root / name
        if len(list(out.glob("*/manifest.json"))) < 4:  # each split has four worlds; collect resumes
            cli.main(["collect", f"split={split}", f"seed={seed}", f"episodes={episodes}", f"out_dir={out}"])
        dirs[name] = out
    return dirs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--adapters", default="none", choices=["none", "lora"], help="model.adapters")
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--minutes", type=float, default=30.0, help="training wall-clock limit")
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "vlcm" / "data")
    parser.add_argument("--extra", nargs="*", default=[], help="more pretrain overrides")
    parser.add_argument("--tag", default="", help="name of this variant (run directory and results file)")
    args = parser.parse_args()
    dirs = ensure_data(args.data)
    suffix = f"-{args.tag}" if args.tag else ""
    run_dir = ROOT / "runs" / "vlcm" / f"tiny-{args.adapters}{suffix}"
    start = time.perf_counter()
    cli.main(["pretrain", f"data.train=[{dirs['train']}]", f"data.calibration=[{dirs['calib']}]",
              f"model.adapters={args.adapters}",
              f"steps={args.steps}", f"time_limit_s={args.minutes * 60}", f"run_dir={run_dir}", "logger.wandb=false",
              "checkpoint_every=100", *args.extra])
    train_s = time.perf_counter() - start
    cli.main(["evaluate-critic", f"checkpoint={run_dir / 'checkpoint'}",
              f"+splits={{id: [{dirs['test']}], ood: [{dirs['ood']}]}}", "clips=100",
              f"run_dir={run_dir / 'evaluation'}"])
    evaluation = json.loads((run_dir / "evaluation" / "evaluation.json").read_text())
    summary = json.loads((run_dir / "summary.json").read_text())
    checks = {}
    for split, floor in (("id", 0.90), ("ood", 0.80)):
        for family, m in evaluation["splits"][split]["families"].items():
            checks[f"{split}/{family}/spearman>={floor}"] = m["spearman"] >= floor
            checks[f"{split}/{family}/picp in [0.85, 0.95]"] = 0.85 <= m["picp"] <= 0.95
    results = {"adapters": args.adapters, "steps": summary["steps"],
               "train_wall_s": summary.get("train_wall_s", train_s),
               "s_per_step": summary["final"].get("time/s_per_step"), "evaluation": evaluation, "checks": checks,
               "overrides": args.extra, "tag": args.tag}
    print((run_dir / "evaluation" / "table.md").read_text())
    print(f"trained {summary['steps']} steps in {results['train_wall_s'] / 60:.1f} min")
    for name, ok in checks.items():
        print(f"  {'PASS' if ok else 'FAIL'} {name}")
    print(f"wrote {write_results(f'vlcm_tiny_{args.adapters}' + suffix.replace('-', '_'), results)}")


if __name__ == "__main__":
    main()
