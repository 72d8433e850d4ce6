"""``marl-vlcm pretrain [critic=<name>] ...``: pretrain a critic on collected clips, through the critic registry
(:mod:`marl_vlcm.critics.pretrain`). ``critic=vlcm`` (the default) trains the MA-VLCM
(``data.train=[DIR,...]``, ``model.*``, ``torchrun`` for DDP: :mod:`marl_vlcm.critics.vlcm.pretrain`),
``critic=mlp`` the observation-MLP control (``like=``, ``data=[...]``: :mod:`marl_vlcm.critics.mlp.pretrain`),
and a plugin critic with a pretrained model its own recipe or the generic value fit (``data=[...]``). Each
writes ``<run_dir>/checkpoint`` (``evaluate-critic checkpoint=`` that folder) and ``<run_dir>/summary.json``."""

from __future__ import annotations

from typing import Any

from marl_vlcm.critics.vlcm.pretrain import VlcmDataConfig, VlcmPretrainConfig  # noqa: F401  (re-exported)

PretrainConfig = VlcmPretrainConfig  # the MA-VLCM's recipe, by its older name


def validate(cfg) -> None:
    """Fail before any work (and before the CLI writes ``config.yaml``): the recipe's own checks. The run
    directory is checked by the CLI and by :func:`run` (:mod:`marl_vlcm.run_dir`)."""
    cfg.validate()


def run(cfg) -> dict[str, Any]:
    from marl_vlcm.critics.pretrain import run

    return run(cfg, job="pretrain")


def register_configs() -> None:
    """Store Hydra's ``pretrain`` config: the ``critic`` group of every critic with a pretrained model, each
    option its pretraining recipe composed at the top level (``critic=vlcm`` by default)."""
    from marl_vlcm.critics.pretrain import register_configs

    register_configs("pretrain")
