"""The tiny MA-VLCM variant grid on this CPU (the paper's Table II and box plots): ``marl-vlcm critic-grid``
with the tiny backbone frozen, with LoRA, and with LoRA but no graph module, each trained like
``bench_vlcm.py``'s best run (28 minutes, MC targets, lr 1e-3) on the same data and evaluated on the same
100 clips per world, ID and OOD.

Run: ``.venv/bin/python benchmarks/bench_vlcm_grid.py [--reuse-lora runs/vlcm/tiny-lora-mc-lr1e-3-norm-seed0]``
(``--reuse-lora``: a finished ``bench_vlcm.py --adapters lora`` run of the same configuration stands in for the
``tiny-lora`` variant, saving its 28 minutes; the grid resumes finished variants). Writes
``benchmarks/results/vlcm_grid_tiny.json``, ``vlcm_grid_tiny.md`` and ``vlcm_grid_tiny_boxplots.png``.
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

from marl_vlcm import cli

from bench_vlcm import ROOT, ensure_data
from common import RESULTS, write_results

# bench_vlcm.py's README configuration (its --extra and budget), shared by every variant
BEST = ["steps=2400", "time_limit_s=1680", "checkpoint_every=100", "data.clip.clips_per_episode=32", "target=mc",
        "data.clip.bootstrap=false", "lr=1e-3"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", type=Path, default=ROOT / "runs" / "vlcm" / "data")
    parser.add_argument("--run-dir", type=Path, default=ROOT / "runs" / "critic-grid-tiny")
    parser.add_argument("--reuse-lora", type=Path, default=None, help="a finished bench_vlcm.py LoRA run")
    args = parser.parse_args()
    dirs = ensure_data(args.data)
    lora = args.run_dir / "tiny-lora"
    if args.reuse_lora and not lora.exists():
        shutil.copytree(args.reuse_lora, lora)
    cli.main(["critic-grid", f"train=[{dirs['train']}]", f"calibration=[{dirs['calib']}]",
              f"+splits={{id: [{dirs['test']}], ood: [{dirs['ood']}]}}", "clips=100", f"run_dir={args.run_dir}",
              "pretrain_overrides=[" + ",".join(f"'{a}'" for a in BEST) + "]"])
    results = json.loads((args.run_dir / "results.json").read_text())
    shutil.copyfile(args.run_dir / "table.md", RESULTS / "vlcm_grid_tiny.md")
    shutil.copyfile(args.run_dir / "boxplots.png", RESULTS / "vlcm_grid_tiny_boxplots.png")
    path = write_results("vlcm_grid_tiny", {"pretrain_overrides": BEST, "reused_lora": str(args.reuse_lora),
                                            "variants": results})
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
