"""``marl-vlcm evaluate-policy checkpoint=PATH``: episodes of a trained actor (deterministic by default), plus
a video.

``evaluation.json`` records the settings it ran with (``episodes``, ``seed``, ``deterministic``) and where the
checkpoint stood (``checkpoint``: its path, ``iteration``, ``frames``, the run's ``total_frames`` and whether
the run was ``finished``); a checkpoint of an unfinished run is evaluated with a warning. The GIF is
``evaluation.gif``, so a ``run_dir`` that is a train run keeps that run's ``eval.gif``."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import MISSING, OmegaConf

from marl_vlcm.algorithms.evaluation import evaluate, record_video
from marl_vlcm.envs.torchrl_env import episode_limit
from marl_vlcm.io import atomic_path
from marl_vlcm.jobs.actors import load_actor  # noqa: F401  (re-exported)

VIDEO = "evaluation.gif"  # not train's eval.gif: evaluating into a train run leaves that run's video alone


def evaluation_dir(checkpoint: str) -> str:
    """The default ``run_dir``: ``<checkpoint's folder>/evaluate/<checkpoint's name>`` (``run/checkpoint.pt``:
    ``run/evaluate/checkpoint``), one folder per checkpoint, so evaluations of two checkpoints never share one."""
    path = Path(checkpoint)
    return str(path.parent / "evaluate" / path.stem)


if not OmegaConf.has_resolver("marl_vlcm.evaluation_dir"):
    OmegaConf.register_new_resolver("marl_vlcm.evaluation_dir", evaluation_dir)


@dataclass
class EvaluatePolicyConfig:
    """Attributes:
        checkpoint: a ``checkpoint.pt`` written by ``marl-vlcm train`` (or one of its ``checkpoints/``).
        episodes: episodes to average.
        seed: seed of the evaluation envs.
        deterministic: act with each action distribution's mode (``false``: sample, as in training).
        video: also write a BEV GIF of one episode (``evaluation.gif``).
        run_dir: where ``evaluation.json`` and ``evaluation.gif`` go (default: beside the checkpoint,
            ``<checkpoint's folder>/evaluate/<checkpoint's name>``).
    """

    checkpoint: str = MISSING
    episodes: int = 8
    seed: int = 20_000
    deterministic: bool = True
    video: bool = True
    run_dir: str = "${marl_vlcm.evaluation_dir:${checkpoint}}"


def validate(cfg: EvaluatePolicyConfig) -> dict[str, Any]:
    """Fail before any work (and before the CLI writes ``config.yaml``) on a count or seed out of range, or a
    checkpoint that is not a finite ``marl-vlcm train`` one; the checkpoint's state."""
    from marl_vlcm.jobs.actors import read_train_checkpoint
    from marl_vlcm.validation import check_positive, check_seed

    check_positive("episodes", cfg.episodes, "int")
    check_seed("seed", cfg.seed)
    return read_train_checkpoint(cfg.checkpoint)


def checkpoint_progress(checkpoint: str, state: dict[str, Any]) -> dict[str, Any]:
    """Where a train checkpoint stands: ``{path, iteration, frames, total_frames, finished}`` (``finished``:
    its run had done every iteration of its ``total_frames`` when it was saved)."""
    config = state["config"]
    iteration, per_batch, total = int(state["iteration"]), int(config["frames_per_batch"]), int(config["total_frames"])
    return {"path": checkpoint, "iteration": iteration, "iterations": total // per_batch,
            "frames": iteration * per_batch, "total_frames": total, "finished": iteration >= total // per_batch}


def run(cfg: EvaluatePolicyConfig) -> dict[str, Any]:
    """Rebuild the actor from the checkpoint's own config and evaluate it; returns ``evaluation.json``'s content."""
    progress = checkpoint_progress(cfg.checkpoint, validate(cfg))
    stage = (f"iteration {progress['iteration']} of {progress['iterations']} ({progress['frames']} of "
             f"{progress['total_frames']} frames)")
    print(f"checkpoint: {cfg.checkpoint}, {stage}, {'finished' if progress['finished'] else 'unfinished'} run")
    if not progress["finished"]:
        print(f"warning: {cfg.checkpoint} is the checkpoint of an unfinished run ({stage}): the return below is "
              "of a policy still in training")
    actor, env_cfg = load_actor(cfg.checkpoint)
    env_kwargs = {"team_reward": env_cfg.team_reward, "backend": getattr(env_cfg, "backend", "batched"),
                  **env_cfg.world_overrides()}
    metrics = evaluate(actor, env_cfg.name, cfg.episodes, cfg.seed,
                       episode_limit(env_cfg.name, env_cfg.world_overrides()),
                       deterministic=cfg.deterministic, **env_kwargs)
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.video:
        record_video(actor, env_cfg.name, out / VIDEO, seed=cfg.seed, **env_cfg.world_overrides())
    result = {"checkpoint": progress, "episodes": cfg.episodes, "seed": cfg.seed,
              "deterministic": cfg.deterministic, **metrics}
    with atomic_path(out / "evaluation.json") as tmp:
        tmp.write_text(json.dumps(result, indent=1))
    print(" ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
    return result


def register_configs() -> None:
    """Store :class:`EvaluatePolicyConfig` as Hydra's ``evaluate-policy`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="evaluate-policy", node=EvaluatePolicyConfig)
