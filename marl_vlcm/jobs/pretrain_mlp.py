"""``marl-vlcm pretrain-mlp like=<VLCM checkpoint>``: the older name of ``marl-vlcm pretrain critic=mlp``, the
pretrained-MLP control critic trained on the same dataset and targets as the MA-VLCM (see
:mod:`marl_vlcm.critics.mlp.pretrain`; ``data``, ``gamma``, ``horizon`` or ``target`` set on the command line
replace the checkpoint's); MAPPO loads it with ``critic=mlp critic.checkpoint=<run_dir>/checkpoint``. The same
keys, the same run; its run directory is guarded as a ``pretrain-mlp`` run's (:mod:`marl_vlcm.run_dir`)."""

from __future__ import annotations

from typing import Any

from marl_vlcm.critics.mlp.pretrain import MlpPretrainConfig


def validate(cfg: MlpPretrainConfig) -> None:
    """:meth:`MlpPretrainConfig.validate`."""
    cfg.validate()


def run(cfg: MlpPretrainConfig) -> dict[str, Any]:
    from marl_vlcm.critics.pretrain import run

    return run(cfg, job="pretrain-mlp")


def register_configs() -> None:
    """Store :class:`MlpPretrainConfig` as Hydra's ``pretrain-mlp`` config (``critic.*`` is the MLP's config)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="pretrain-mlp", node=MlpPretrainConfig)
