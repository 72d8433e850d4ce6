"""Centralized critics: each reads declared tensordict keys and writes ``("agents", "state_value")``
of shape ``[*B, n_agents, 1]`` (see :mod:`marl_vlcm.critics.base`); a critic that is pretrained also has a
pretrained model (:mod:`marl_vlcm.critics.pretrained`), whose checkpoints :mod:`marl_vlcm.critics.checkpoint`
reads and writes, pretrained by :mod:`marl_vlcm.critics.pretrain`."""

from marl_vlcm.critics.registry import (
    WorldInfo,
    critic_config_class,
    critic_names,
    make_critic,
    pretrained_class,
    pretrained_names,
    register_critic,
)

__all__ = ["WorldInfo", "critic_config_class", "critic_names", "make_critic", "pretrained_class", "pretrained_names",
           "register_critic"]
