"""``marl-vlcm pretrain-mlp like=<VLCM checkpoint>``: the pretrained-MLP control critic, trained on the same
dataset and targets as the MA-VLCM (see :mod:`marl_vlcm.critics.mlp.pretrain`; ``data``, ``gamma``,
``horizon`` or ``target`` set on the command line replace the checkpoint's); MAPPO loads it with
``critic=mlp critic.checkpoint=<run_dir>/checkpoint``."""

from __future__ import annotations

from typing import Any

from marl_vlcm.critics.mlp.pretrain import MlpPretrainConfig


def validate(cfg: MlpPretrainConfig) -> None:
    """Fail before any work on a value out of range, missing data or a ``like`` that is not a checkpoint (the
    run directory is checked by the CLI and by :func:`run`)."""
    from marl_vlcm.critics.mlp.pretrain import resolve
    from marl_vlcm.validation import check_interval, check_positive, check_seed

    check_seed("seed", cfg.seed)
    check_positive("lr", cfg.lr, "learning rate")
    if cfg.gamma is not None:  # None: the like card's (checked when it was trained) or the default
        check_interval("gamma", cfg.gamma, 0.0, 1.0, low_open=True, high_open=False)
    check_interval("ema", cfg.ema, 0.0, 1.0, low_open=False, high_open=True)
    resolve(cfg)


def run(cfg: MlpPretrainConfig) -> dict[str, Any]:
    from marl_vlcm.critics.mlp.pretrain import run as pretrain
    from marl_vlcm.run_dir import check_run_dir

    validate(cfg)
    check_run_dir("pretrain-mlp", cfg.run_dir, overwrite=cfg.overwrite)
    return pretrain(cfg)


def register_configs() -> None:
    """Store :class:`MlpPretrainConfig` as Hydra's ``pretrain-mlp`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="pretrain-mlp", node=MlpPretrainConfig)
