"""``marl-vlcm evaluate-policy checkpoint=PATH``: episodes of a trained actor (deterministic by default), plus
a video."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from omegaconf import MISSING

from marl_vlcm.algorithms.evaluation import evaluate, record_video
from marl_vlcm.envs.torchrl_env import episode_limit
from marl_vlcm.io import atomic_path
from marl_vlcm.jobs.actors import load_actor  # noqa: F401  (re-exported)


@dataclass
class EvaluatePolicyConfig:
    """Attributes:
        checkpoint: a ``checkpoint.pt`` written by ``marl-vlcm train``.
        episodes: episodes to average.
        seed: seed of the evaluation envs.
        deterministic: act with each action distribution's mode (``false``: sample, as in training).
        video: also write a BEV GIF of one episode.
        run_dir: where ``evaluation.json`` and ``eval.gif`` go (default: beside the checkpoint).
    """

    checkpoint: str = MISSING
    episodes: int = 8
    seed: int = 20_000
    deterministic: bool = True
    video: bool = True
    run_dir: str = "${oc.env:PWD}/runs/evaluate"


def validate(cfg: EvaluatePolicyConfig) -> None:
    """Fail before any work (and before the CLI writes ``config.yaml``) on a count or seed out of range, or a
    checkpoint that is not a finite ``marl-vlcm train`` one."""
    from marl_vlcm.jobs.actors import read_train_checkpoint
    from marl_vlcm.validation import check_positive, check_seed

    check_positive("episodes", cfg.episodes, "int")
    check_seed("seed", cfg.seed)
    read_train_checkpoint(cfg.checkpoint)


def run(cfg: EvaluatePolicyConfig) -> dict[str, float]:
    """Rebuild the actor from the checkpoint's own config and evaluate it."""
    validate(cfg)
    actor, env_cfg = load_actor(cfg.checkpoint)
    env_kwargs = {"team_reward": env_cfg.team_reward, "backend": getattr(env_cfg, "backend", "batched"),
                  **env_cfg.world_overrides()}
    metrics = evaluate(actor, env_cfg.name, cfg.episodes, cfg.seed,
                       episode_limit(env_cfg.name, env_cfg.world_overrides()),
                       deterministic=cfg.deterministic, **env_kwargs)
    out = Path(cfg.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.video:
        record_video(actor, env_cfg.name, out / "eval.gif", seed=cfg.seed, **env_cfg.world_overrides())
    with atomic_path(out / "evaluation.json") as tmp:
        tmp.write_text(json.dumps({"checkpoint": cfg.checkpoint, **metrics}, indent=1))
    print(" ".join(f"{k}={v:.3f}" for k, v in metrics.items()))
    return metrics


def register_configs() -> None:
    """Store :class:`EvaluatePolicyConfig` as Hydra's ``evaluate-policy`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="evaluate-policy", node=EvaluatePolicyConfig)
