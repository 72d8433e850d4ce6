"""The runs of ``marl-vlcm compare`` as a grid (:mod:`marl_vlcm.grid`): one ``marl-vlcm train`` per task,
critic and seed, its record (what its results depend on) and its replay check."""

from __future__ import annotations

import math
import tempfile
from dataclasses import asdict
from pathlib import Path
from typing import Any

from marl_vlcm import grid
from marl_vlcm.jobs.compare.config import (
    CHECKPOINT_OF,
    CompareConfig,
    CompareTask,
    checkpoint_list,
    task_critics,
    task_seeds,
    train_args,
)

RECORD = "compare_run.json"
# train settings that do not change a run's results (a grid may continue with others)
NOT_RECORDED = ("run_dir", "threads", "resume", "defaults")


def run_key(task: CompareTask, critic: str, seed: int) -> str:
    return f"{task.name}/{critic}/seed{seed}"


def jobs(cfg: CompareConfig) -> list[tuple[CompareTask, str, int]]:
    """Every (task, critic, seed) of the grid, in its order."""
    return [(t, c, s) for t in cfg.tasks for c in task_critics(cfg, t) for s in task_seeds(cfg, t)]


def resolved(config: Any) -> dict[str, Any]:
    """A resolved train config as JSON values, without the settings that do not change results."""
    import json

    values = json.loads(json.dumps(asdict(config), default=str))
    return {k: v for k, v in values.items() if k not in NOT_RECORDED}


def record(cfg: CompareConfig, args: list[str], critic: str, config: Any | None = None) -> dict[str, Any]:
    """What must match for a finished run to be reused: its train arguments (but ``run_dir`` and
    ``threads``), its resolved train config, its code scope (:func:`marl_vlcm.grid.code_scope`) and the
    fingerprints (weights and config) of the checkpoints its critic loads."""
    setting = CHECKPOINT_OF.get(critic)
    chosen = [a.split("=", 1)[1] for a in args if a.startswith("critic.checkpoint=")]  # the seed's (train_args)
    loads = {"vlcm" if setting == "checkpoint" else "mlp": chosen[-1]} if setting and chosen else {}
    out = {"args": sorted(a for a in args if not a.startswith(("run_dir=", "threads="))),
           "code": grid.code_scope(args),
           "checkpoints": {k: grid.checkpoint_fingerprint(v) for k, v in loads.items()}}
    if config is not None:
        out["config"] = resolved(config)
    return out


def _same_number(a: Any, b: Any) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def replay_differences(run: grid.GridRun) -> list[str]:
    """The metrics in which this code, running the finished run again up to its first evaluation (its first
    iteration when it has none: same seed, arguments and checkpoints, in a temporary folder), differs from
    what the run logged at those points: every metric of the curve but the timings, so the train metrics
    (losses, entropy, returns, value quality) and the evaluation the statistics read. Empty: reproduced."""
    args, threads = run.extra["args"], run.extra.get("threads")
    curve = grid.read_json(run.steps[0].done)["curve"]
    last = next((i for i, point in enumerate(curve) if any(k.startswith("eval/") for k in point)), 0)
    with tempfile.TemporaryDirectory(prefix="replay-", dir=run.run_dir.parent) as tmp:
        replay = [a for a in args if not a.startswith(("total_frames=", "run_dir="))]
        replay += [f"total_frames={curve[last]['frames']}", f"run_dir={tmp}"]
        grid.run_job("train", replay, Path(tmp) / "train.log", threads)
        again = grid.read_json(Path(tmp) / "summary.json")["curve"]
    if len(again) != last + 1:
        return [f"points ({last + 1} logged, {len(again)} replayed)"]
    differ = sorted({k for before, now in zip(curve[:last + 1], again) for k in set(before) | set(now)
                     if not k.startswith("time/") and not _same_number(before.get(k), now.get(k))})
    return differ


def grid_runs(cfg: CompareConfig, root: Path, configs: list[Any] | None = None) -> list[grid.GridRun]:
    """The grid of ``cfg`` under ``root``: per run its train step (resumed from ``checkpoint.pt``), record
    and replay check (``cfg.replay``); ``configs``: the resolved train configs, in :func:`jobs` order."""
    out = []
    for i, (task, critic, seed) in enumerate(jobs(cfg)):
        run_dir = root / task.name / critic / f"seed{seed}"
        args = train_args(cfg, task, critic, seed, run_dir)
        step = grid.Step("train", args, run_dir / "summary.json", run_dir / "train.log", run_dir / "checkpoint.pt")
        out.append(grid.GridRun(run_key(task, critic, seed), run_dir, [step],
                                record(cfg, args, critic, configs[i] if configs else None),
                                replay_differences if cfg.replay else None,
                                extra={"args": args, "threads": cfg.threads}))
    return out


def checkpoint_provenance(cfg: CompareConfig) -> dict[str, list[dict[str, Any]]]:
    """Per checkpoint setting, each pretrained checkpoint the grid loads: its path, the optimizer steps it
    was trained for and reached, its pretraining seed, and the MAPPO seeds that load it."""
    from marl_vlcm.critics.mlp.config import read_checkpoint_config
    from marl_vlcm.hub import read_card

    out: dict[str, list[dict[str, Any]]] = {}
    for setting in ("checkpoint", "mlp_checkpoint"):
        groups: dict[tuple[str, ...], list[CompareTask]] = {}  # tasks by the checkpoints they load
        for task in cfg.tasks:
            groups.setdefault(tuple(checkpoint_list(cfg, setting, task)), []).append(task)
        rows = []
        for paths, tasks in ((p, t) for p, t in groups.items() if p):
            seeds = sorted({s for t in tasks for s in task_seeds(cfg, t)})
            for i, path in enumerate(paths):
                if setting == "checkpoint":
                    card = read_card(path)
                    trained = {"steps": card.get("recipe", {}).get("steps"), "step": card.get("step"),
                               "seed": card.get("recipe", {}).get("seed")}
                else:
                    training = read_checkpoint_config(path)["training"]
                    trained = {"steps": training.get("steps"), "step": training.get("steps"),
                               "seed": training.get("seed")}
                rows.append({"path": str(path), **trained, "mappo_seeds": [s for s in seeds if s % len(paths) == i],
                             "tasks": [t.name for t in tasks]})
        if rows:
            out[setting] = rows
    return out

