"""Critic registry: ``critic=<name>`` picks a config dataclass and a module, imported only when built; the same
name finds the critic's pretrained model (what a checkpoint holds: ``evaluate-critic``, ``critic.checkpoint``)
and its pretraining (``pretrain critic=<name>``)."""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from typing import Any, NamedTuple

from marl_vlcm.envs.info import WorldInfo  # noqa: F401  (re-exported: critics are sized by what the env declares)


class CriticEntry(NamedTuple):
    """What a registered name stands for; each a class or an import path (``"module:Class"``).

    Attributes:
        config: the config dataclass (``critic=<name>`` in ``train``; its ``name`` field defaults to the name).
        critic: MAPPO's critic class, built as ``cls(cfg, world)``.
        pretrained: the :class:`~marl_vlcm.critics.pretrained.PretrainedCritic` its checkpoints hold
            (``None``: the critic has none: it is neither pretrained nor evaluated).
        pretrain: its pretraining recipe config (:class:`~marl_vlcm.critics.pretrained.PretrainRecipe`;
            ``None`` with a ``pretrained`` model: the generic value fit, :mod:`marl_vlcm.critics.pretrain`).
    """

    config: str | type
    critic: str | type
    pretrained: str | type | None = None
    pretrain: str | type | None = None


# name -> entry; heavy critics stay unimported until built. Add entries with :func:`register_critic`, not by
# editing this dict.
CRITICS: dict[str, CriticEntry] = {
    "mlp": CriticEntry("marl_vlcm.critics.mlp.config:MlpCriticConfig", "marl_vlcm.critics.mlp.model:MlpCritic",
                       pretrained="marl_vlcm.critics.mlp.model:ObservationValueNet",
                       pretrain="marl_vlcm.critics.mlp.pretrain:MlpPretrainConfig"),
    "vlcm": CriticEntry("marl_vlcm.critics.vlcm.config:VlcmCriticConfig", "marl_vlcm.critics.vlcm.critic:VlcmCritic",
                        pretrained="marl_vlcm.critics.vlcm.model:VisionLanguageCritic",
                        pretrain="marl_vlcm.critics.vlcm.pretrain:VlcmPretrainConfig"),
}


def register_critic(name: str, config: str | type, critic: str | type | None = None, *,
                    pretrained: str | type | None = None, pretrain: str | type | None = None) -> Callable | None:
    """Register critic ``name`` (``critic=<name>``): its config dataclass and its critic class, and optionally
    the pretrained model its checkpoints hold and its pretraining recipe (:class:`CriticEntry`).

    Either call it with both, ``register_critic("mine", MyConfig, MyCritic)`` (classes or "module:Class"
    import paths), or use it as a class decorator, ``@register_critic("mine", MyConfig)``. The config is a
    dataclass whose ``name`` field defaults to ``name``; the critic class is built as ``cls(cfg, world)``.
    A ``pretrained`` class sets ``critic_name = name``.

    Raises:
        ValueError: ``name`` is taken, a config class given directly has no ``name`` field defaulting to it,
            or a pretrained class given directly names another critic.
    """
    if name in CRITICS:
        raise ValueError(f"critic {name!r} is already registered; registered critics: {', '.join(critic_names())}")
    if isinstance(config, type):
        fields = {f.name: f for f in dataclasses.fields(config)} if dataclasses.is_dataclass(config) else {}
        if "name" not in fields or fields["name"].default != name:
            raise ValueError(f"config {config.__name__} of critic {name!r} must be a dataclass with "
                             f"`name: str = {name!r}`")
    if isinstance(pretrained, type):
        _check_pretrained(name, pretrained)
    if critic is not None:
        CRITICS[name] = CriticEntry(config, critic, pretrained, pretrain)
        return None

    def decorate(cls: type) -> type:
        CRITICS[name] = CriticEntry(config, cls, pretrained, pretrain)
        return cls

    return decorate


def _check_pretrained(name: str, cls: type) -> type:
    if getattr(cls, "critic_name", None) != name:
        raise ValueError(f"pretrained model {cls.__name__} of critic {name!r} must set `critic_name = {name!r}` "
                         f"(it sets {getattr(cls, 'critic_name', None)!r}): its checkpoints name their critic")
    return cls


def _load(path: str | type) -> Any:
    if not isinstance(path, str):
        return path
    module, attr = path.split(":")
    return getattr(importlib.import_module(module), attr)


def critic_names() -> list[str]:
    """All registered critic names."""
    return sorted(CRITICS)


def _entry(name: str) -> CriticEntry:
    if name not in CRITICS:
        raise ValueError(f"critic={name!r} is invalid; valid critics: {', '.join(critic_names())}")
    return CRITICS[name]


def critic_config_class(name: str) -> type:
    """The config dataclass of critic ``name``; a ``ValueError`` lists the valid names otherwise."""
    return _load(_entry(name).config)


def critic_option(name: str) -> dict[str, Any]:
    """``ConfigStore.store`` arguments (``node``, ``package``) of ``critic=<name>`` in ``train``: the config
    class, and when it declares settings MAPPO must use with it (``algorithm_settings``, e.g. the MA-VLCM's
    ``value_norm: false``), a global node that sets them too, so that ``critic=<name>`` alone takes them (a
    setting given on the command line still wins, for the critic's checks to refuse)."""
    config = critic_config_class(name)
    settings = getattr(config, "algorithm_settings", None)
    if not settings:
        return {"node": config}
    return {"node": {"critic": config, "algorithm": dict(settings)}, "package": "_global_"}


def critic_env_kwargs(cfg: Any) -> dict[str, Any]:
    """What the env must emit for the critic ``cfg`` describes (e.g. BEV frames); ``{}`` for most."""
    env_kwargs = getattr(cfg, "env_kwargs", None)
    return env_kwargs() if callable(env_kwargs) else {}


def make_critic(cfg: Any, world: WorldInfo):
    """Build the critic that ``cfg.name`` registers, sized for ``world``."""
    return _load(_entry(cfg.name).critic)(cfg, world)


def pretrained_names() -> list[str]:
    """The registered critics that have a pretrained model (those ``pretrain`` and ``evaluate-critic`` serve)."""
    return sorted(name for name, entry in CRITICS.items() if entry.pretrained is not None)


def pretrained_class(name: str) -> type:
    """The :class:`~marl_vlcm.critics.pretrained.PretrainedCritic` of critic ``name``; a ``ValueError`` when
    ``name`` is not registered or has none."""
    entry = _entry(name)
    if entry.pretrained is None:
        raise ValueError(f"critic {name!r} has no pretrained model (register it with register_critic(..., "
                         f"pretrained=Model)); critics with one: {', '.join(pretrained_names())}")
    return _check_pretrained(name, _load(entry.pretrained))


def pretrain_recipe(name: str) -> type | None:
    """The pretraining recipe config of critic ``name`` (``None``: it has a pretrained model and no recipe of its
    own, so the generic value fit pretrains it); a ``ValueError`` when it has no pretrained model."""
    pretrained_class(name)
    recipe = _entry(name).pretrain
    return None if recipe is None else _load(recipe)
