"""Trained actors from ``marl-vlcm train`` checkpoints: shared by the jobs that run policies (evaluate-policy,
collect), so that no job imports another."""

from __future__ import annotations

from typing import Any

from omegaconf import OmegaConf

from marl_vlcm.algorithms.actor import ActorConfig, make_actor
from marl_vlcm.checkpoint import load_checkpoint, non_finite_tensors, wrapped_layout_keys
from marl_vlcm.envs.torchrl_env import make_train_env
from marl_vlcm.jobs.train_config import EnvConfig


def read_train_checkpoint(checkpoint: str) -> dict[str, Any]:
    """The state of a ``marl-vlcm train`` checkpoint; a ``ValueError`` says what the file is instead (a
    pretraining state, another file) and a checkpoint holding NaN or infinite tensors is refused."""
    state = load_checkpoint(checkpoint)
    if not isinstance(state, dict) or not {"learner", "config"} <= set(state):
        kind = "a marl-vlcm pretrain trainer state" if isinstance(state, dict) and "ema" in state else "another file"
        keys = sorted(state)[:6] if isinstance(state, dict) else type(state).__name__
        raise ValueError(f"checkpoint={checkpoint} is not a marl-vlcm train checkpoint but {kind} (it holds {keys}; "
                         "a train checkpoint holds learner and config): give <train run_dir>/checkpoint.pt")
    bad = non_finite_tensors(state["learner"])
    if bad:
        raise ValueError(f"checkpoint {checkpoint} holds {len(bad)} non-finite tensor(s) ({', '.join(bad[:4])}); "
                         "refusing to use it (the run diverged: use an earlier checkpoint)")
    return state


def load_actor(checkpoint: str) -> tuple[Any, EnvConfig]:
    """The trained actor of a ``marl-vlcm train`` checkpoint (rebuilt from the checkpoint's own config)
    and the env config it was trained on."""
    state = read_train_checkpoint(checkpoint)
    train_cfg = state["config"]
    env_cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(EnvConfig), train_cfg["env"]))
    actor_cfg = OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(ActorConfig), train_cfg["actor"]))
    env_kwargs = {"team_reward": env_cfg.team_reward, "backend": getattr(env_cfg, "backend", "batched"),
                  **env_cfg.world_overrides()}
    # evaluation runs in fp32 whatever precision trained the actor: its state keys are the same in each
    actor = make_actor(actor_cfg, make_train_env(env_cfg.name, 1, **env_kwargs))
    learner = wrapped_layout_keys(state["learner"], [f"actor.{k}" for k in actor.state_dict()])
    actor.load_state_dict({k[len("actor."):]: v for k, v in learner.items() if k.startswith("actor.")})
    return actor, env_cfg
