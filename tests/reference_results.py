"""Figures that fixed seeds must keep giving: tiny MAPPO runs on both worlds, a tiny collection and a tiny
MA-VLCM pretraining, all in fp32; and the same MAPPO runs in bf16. ``tests/test_same_results.py`` runs the
same jobs and compares with the recorded files.

Run: ``python tests/reference_results.py [OUT.json] [--bf16]`` (default: print the fp32 figures). Run it on a
git ref to record that ref's figures: ``git worktree add /tmp/ref REF && (cd /tmp/ref && PYTHONPATH=. python
tests/reference_results.py)``.
"""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path
from typing import Any

TRAIN = ["critic=mlp", "seed=0", "precision=fp32", "total_frames=160", "frames_per_batch=80", "env.num_envs=4",
         "env.max_steps=10", "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
         "eval.episodes=2", "eval.video=false", "logger.wandb=false"]
COLLECT = ["env=offroad-2ag", "+overrides.map_size=24", "+overrides.max_steps=12", "episodes=4",
           "episodes_per_shard=2", "pilot_episodes=1", "seed=0",
           "levels=[{name: random, kind: random}, {name: expert}]"]
PRETRAIN = ["steps=3", "seed=0", "data.clip.horizon=4", "data.clip.clips_per_episode=2", "data.clip.shuffle_buffer=4",
            "data.workers=0", "batch_size=2", "micro_batch=2", "model.gat_hidden=16", "model.gat_heads=2",
            "warmup_steps=1", "stats_clips=8", "logger.wandb=false", "checkpoint_every=3"]
WORLDS = ("rware-tiny-2ag", "offroad-3ag")
TRAIN_KEYS = ("train/loss_critic", "train/loss_objective", "train/entropy", "train/explained_variance",
              "eval/team_return")


def measure_train(root: Path, precision: str = "fp32") -> dict[str, Any]:
    """Run the tiny MAPPO runs under ``root`` in ``precision`` and return their curves' figures."""
    from marl_vlcm import cli

    figures: dict[str, Any] = {}
    for world in WORLDS:
        run_dir = root / "train" / world
        cli.main(["train", f"env={world}", f"run_dir={run_dir}", *TRAIN, f"precision={precision}"])
        curve = json.loads((run_dir / "summary.json").read_text())["curve"]
        figures[f"train/{world}"] = [{k: point[k] for k in TRAIN_KEYS if k in point} for point in curve]
    return figures


def measure(root: Path) -> dict[str, Any]:
    """Run the jobs under ``root`` (all in fp32) and return their figures."""
    from marl_vlcm import cli

    figures = measure_train(root)
    data = root / "data"
    cli.main(["collect", f"out_dir={data}", *COLLECT])
    manifest = json.loads((data / "manifest.json").read_text())
    figures["collect/levels"] = [{k: lv[k] for k in ("name", "episodes", "mean", "min", "max")}
                                 for lv in manifest["levels"]]
    pretrain_dir = root / "pretrain"
    cli.main(["pretrain", f"data.train=[{data}]", f"run_dir={pretrain_dir}", *PRETRAIN])
    history = json.loads((pretrain_dir / "summary.json").read_text())["history"]
    figures["pretrain/losses"] = [{k: v for k, v in step.items() if k.startswith("loss/")} for step in history]
    return figures


def main() -> None:
    args = [a for a in sys.argv[1:] if a != "--bf16"]
    bf16 = "--bf16" in sys.argv[1:]
    out = Path(args[0]).resolve() if args else None  # cli.main rewrites sys.argv
    with tempfile.TemporaryDirectory() as tmp:
        figures = measure_train(Path(tmp), "bf16") if bf16 else measure(Path(tmp))
    text = json.dumps(figures, indent=1, sort_keys=True)
    if out is not None:
        out.write_text(text + "\n")
    else:
        print(text)


if __name__ == "__main__":
    main()
