"""The runs of ``marl-vlcm compare`` as a grid (:mod:`marl_vlcm.experiments.grid`): one ``marl-vlcm train`` per
task, critic and seed, started from its resolved config, its record (what its results depend on) and its replay
check."""

from __future__ import annotations

import dataclasses
import json
import math
import tempfile
from pathlib import Path
from typing import Any

from marl_vlcm import configs
from marl_vlcm.experiments import grid
from marl_vlcm.experiments.compare.config import (
    CHECKPOINT_OF,
    CompareConfig,
    CompareTask,
    checkpoint_list,
    task_critics,
    task_seeds,
)

RECORD = "compare_run.json"


def run_key(task: CompareTask, critic: str, seed: int) -> str:
    return f"{task.name}/{critic}/seed{seed}"


def jobs(cfg: CompareConfig) -> list[tuple[CompareTask, str, int]]:
    """Every (task, critic, seed) of the grid, in its order."""
    return [(t, c, s) for t in cfg.tasks for c in task_critics(cfg, t) for s in task_seeds(cfg, t)]


def record(critic: str, config: Any) -> dict[str, Any]:
    """What must match for a finished run to be reused: its resolved train config (but the settings that
    change no result, :data:`marl_vlcm.configs.NOT_RESULTS`) and the fingerprints (weights and config) of the
    checkpoints its critic loads (its code is the ``code.json`` its train job wrote: the grid's reuse rule)."""
    setting = CHECKPOINT_OF.get(critic)
    loads = {"vlcm" if setting == "checkpoint" else "mlp": config.critic.checkpoint} if setting else {}
    return {"config": configs.resolved(config),
            "checkpoints": {k: grid.checkpoint_fingerprint(v) for k, v in loads.items()}}


def _same_number(a: Any, b: Any) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def replay_differences(run: grid.GridRun) -> list[str]:
    """The metrics in which this code, running the finished run again up to its first evaluation (its first
    iteration when it has none: same seed, arguments and checkpoints, in a temporary folder), differs from
    what the run logged at those points: every metric of the curve but the timings, so the train metrics
    (losses, entropy, returns, value quality) and the evaluation the statistics read. Empty: reproduced."""
    step, threads = run.steps[0], run.extra.get("threads")
    curve = grid.read_json(step.done)["curve"]
    last = next((i for i, point in enumerate(curve) if any(k.startswith("eval/") for k in point)), 0)
    with tempfile.TemporaryDirectory(prefix="replay-", dir=run.run_dir.parent) as tmp:
        replay = grid.Step.of("train", dataclasses.replace(step.config, total_frames=curve[last]["frames"],
                                                           run_dir=tmp), step.choices,
                              Path(tmp) / "summary.json", Path(tmp) / "train.log")
        grid.run_job("train", replay.command(resume=False), replay.log, threads)
        again = grid.read_json(replay.done)["curve"]
        code = Path(tmp) / "code.json"  # the replay's code record: the run's own if it has none
        run.extra["replay_code"] = [grid.read_json(code) if code.is_file() else None]
    if len(again) != last + 1:
        return [f"points ({last + 1} logged, {len(again)} replayed)"]
    differ = sorted({k for before, now in zip(curve[:last + 1], again) for k in set(before) | set(now)
                     if not k.startswith("time/") and not _same_number(before.get(k), now.get(k))})
    return differ


def cell_key(config: Any) -> str:
    """What the seeds of one cell share: the run's resolved train config but its seed and folder (a critic
    checkpoint chosen by seed puts seeds of one task and critic in different cells)."""
    values = configs.resolved(config, skip=("seed", "run_dir"))
    return json.dumps(values, sort_keys=True)


def grid_runs(cfg: CompareConfig, root: Path, configs: list[tuple[Any, dict[str, str]]]) -> list[grid.GridRun]:
    """The grid of ``cfg`` under ``root``: per run its train step (started from the run's ``config.yaml``,
    resumed from ``checkpoint.pt``), record and replay check (``cfg.replay``); ``configs``: the resolved train
    configs and their group choices, in :func:`jobs` order (``compare.validate``)."""
    out = []
    for (task, critic, seed), (config, choices) in zip(jobs(cfg), configs, strict=True):
        run_dir = root / task.name / critic / f"seed{seed}"
        config = dataclasses.replace(config, run_dir=str(run_dir))
        step = grid.Step.of("train", config, choices, run_dir / "summary.json", run_dir / "train.log",
                            run_dir / "checkpoint.pt")
        out.append(grid.GridRun(run_key(task, critic, seed), run_dir, [step], record(critic, config),
                                replay_differences if cfg.replay else None, extra={"threads": cfg.threads},
                                cell=cell_key(config)))
    return out


def checkpoint_provenance(cfg: CompareConfig) -> dict[str, list[dict[str, Any]]]:
    """Per checkpoint setting, each pretrained checkpoint the grid loads: its path, the optimizer steps it
    was trained for and reached, its pretraining seed, and the MAPPO seeds that load it."""
    from marl_vlcm.critics.checkpoint import read_card
    from marl_vlcm.critics.mlp.config import read_checkpoint_config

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

