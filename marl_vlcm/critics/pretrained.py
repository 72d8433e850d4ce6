"""The pretrained-critic contract: what ``marl-vlcm pretrain critic=<name>`` trains and saves,
``evaluate-critic checkpoint=<dir>`` loads and values clips with, and a MAPPO critic starts from.

A :class:`PretrainedCritic` is a value model with a config dataclass (:attr:`~PretrainedCritic.config_class`)
and the Hugging Face Hub's conventions (``huggingface_hub.ModelHubMixin``): ``save_pretrained(folder)`` writes
``config.json`` (the config's fields, ``"critic"``: the registered name, and ``"training"``: how it was
trained) and ``model.safetensors``, atomically; ``from_pretrained(folder_or_hub_id, revision=...)`` reads
them back without running code (safetensors and JSON only); ``push_to_hub(repo_id)`` uploads the folder. The
helpers it writes and reads with are :mod:`marl_vlcm.critics.checkpoint`'s.

It values clips (:meth:`~PretrainedCritic.value_clips`, what ``evaluate-critic`` calls on a collated batch of
:mod:`marl_vlcm.data` clips) or, the simpler way, single states (:meth:`~PretrainedCritic.value_states`: the
base's ``value_clips`` values each clip's valued step, :func:`states_at`). The MLP
(:class:`~marl_vlcm.critics.mlp.model.ObservationValueNet`) values states, the MA-VLCM
(:class:`~marl_vlcm.critics.vlcm.model.VisionLanguageCritic`) whole clips; a plugin critic registers its own
with ``register_critic(name, Config, Critic, pretrained=Model)`` (docs/extending.md).

A critic pretrains with its own recipe (``register_critic(..., pretrain=RecipeConfig)``, e.g. the MA-VLCM's
:class:`~marl_vlcm.critics.vlcm.pretrain.VlcmPretrainConfig`) or, without one, with the generic value fit
of :mod:`marl_vlcm.critics.pretrain` (any model that values states). A recipe config is a dataclass with
``run_dir`` and ``overwrite`` (:class:`PretrainRecipe`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any, ClassVar, Protocol

import torch
from huggingface_hub import ModelHubMixin
from tensordict import TensorDict
from torch import nn

from marl_vlcm.critics import checkpoint as files

# the per-step entries of a collated clip batch (``[B, L, ...]``) that :func:`states_at` takes at the valued step
STEP_KEYS = ("obs", "actions", "adjacency", "time_left", "valid", "frames")
# the per-clip entries it keeps as they are
CLIP_KEYS = ("agent_mask", "obs_mask", "action_mask")


class PretrainRecipe(Protocol):
    """The config of a critic's pretraining (``pretrain critic=<name>``): a dataclass the ``pretrain`` job
    composes, validates before anything is written (:meth:`validate`) and runs (:meth:`run`, which writes
    ``<run_dir>/checkpoint`` and ``<run_dir>/summary.json`` and returns the summary)."""

    run_dir: str
    overwrite: bool

    def validate(self) -> None: ...

    def run(self) -> dict[str, Any]: ...


def states_at(clips: TensorDict) -> TensorDict:
    """The state each clip of a collated batch is valued at (its ``value_index``), as a ``[B]`` TensorDict:
    ``obs [B, n, p]``, ``actions [B, n, a]`` (as the clips carry them: ``previous`` or ``current``),
    ``adjacency [B, n, n]``, ``time_left [B]`` (steps before the episode's time limit), ``frames [B, 3, r, r]``
    (when decoded), ``agent_mask [B, n]``, ``obs_mask``, ``action_mask``, and the non-tensor ``world``,
    ``prompt`` and ``layout`` of each clip."""
    rows = torch.arange(clips.batch_size[0], device=clips["value_index"].device)
    at = clips["value_index"]
    out = TensorDict({key: clips[key][rows, at] for key in STEP_KEYS if key in clips.keys()},
                     batch_size=clips.batch_size)
    for key in CLIP_KEYS:
        if key in clips.keys():
            out[key] = clips[key]
    for key in ("world", "prompt", "layout"):
        if key in clips.keys():
            out[key] = clips[key]
    return out


class PretrainedCritic(nn.Module, ModelHubMixin, library_name="marl-vlcm",
                       tags=["multi-agent-reinforcement-learning", "value-function"]):
    """Base of the pretrained value models (see the module docstring).

    Subclasses set :attr:`critic_name` (the name they are registered under) and :attr:`config_class`, take
    their config as ``__init__(cfg)`` and implement :meth:`value_states` or :meth:`value_clips`.

    Attributes:
        cfg: the config (an instance of :attr:`config_class`).
        card: how the model was trained (``config.json``'s ``"training"``): the discount, target, data and
            recipe, and for clip models the clips' convention, horizon and actions; ``{}`` for a fresh model.
    """

    critic_name: ClassVar[str] = ""
    config_class: ClassVar[type] = object
    # whether ``value_clips`` gives a calibrated interval (``lower``/``upper``), and reads the clips' frames
    interval: ClassVar[bool] = False
    reads_frames: ClassVar[bool] = False

    def __init_subclass__(cls, **kwargs: Any) -> None:
        """Refuse, when the class is defined, a model that implements neither way of valuing."""
        super().__init_subclass__(**kwargs)
        if cls.value_states is PretrainedCritic.value_states and cls.value_clips is PretrainedCritic.value_clips:
            raise TypeError(f"{cls.__name__} implements neither value_states nor value_clips; a PretrainedCritic "
                            "values single states (value_states) or clips (value_clips)")

    def __init__(self, cfg: Any) -> None:
        super().__init__()
        self.cfg = cfg
        self.card: dict[str, Any] = {}

    # -- valuation -----------------------------------------------------------------------------------------
    def value_states(self, states: TensorDict) -> torch.Tensor:
        """``[B]`` values of the states of :func:`states_at` (a model that values single states implements this;
        a clip model, which overrides :meth:`value_clips` instead, has no single-state value)."""
        raise TypeError(f"{type(self).__name__} values clips (value_clips), not single states")

    def value_clips(self, clips: TensorDict) -> dict[str, torch.Tensor]:
        """``{"value", "lower", "upper"}`` (``[B]`` each) of each clip of a collated batch at its valued step;
        the base values the clips' valued states (:meth:`value_states`), with no interval (lower = upper)."""
        value = self.value_states(states_at(clips))
        return {"value": value, "lower": value, "upper": value}

    def set_value_statistics(self, mean: float, std: float) -> None:
        """The mean and standard deviation of the training returns, given once before the generic value fit
        (:mod:`marl_vlcm.critics.pretrain`) trains: a model that predicts ``mean + std * head`` sets its shift
        and scale here (the default does nothing)."""

    def clip_settings(self) -> dict[str, Any]:
        """How the clips this model values are cut (:class:`marl_vlcm.data.ClipConfig` fields ``horizon``,
        ``convention``, ``gamma``, ``actions``, ``constant_prompt``): a state model reads one step, the valued
        one, with the discount it was trained on."""
        return {"horizon": 1, "convention": "causal", "gamma": float(self.card.get("gamma", 0.99)),
                "actions": self.card.get("actions", "previous"), "constant_prompt": None}

    def describe(self) -> dict[str, Any]:
        """What ``evaluate-critic`` says of the model: ``kind`` (its table's title) and entries it adds to
        ``evaluation.json``."""
        return {"kind": self.critic_name}

    def record_evaluation(self, directory: str | Path, table: str) -> None:
        """Keep ``evaluate-critic``'s table with the checkpoint in ``directory`` (the MA-VLCM writes it into its
        model card); the default keeps nothing."""

    # -- saving --------------------------------------------------------------------------------------------
    def pretrained_state(self) -> dict[str, torch.Tensor]:
        """The tensors a checkpoint holds (the default: the whole ``state_dict``)."""
        return self.state_dict()

    def config_dict(self) -> dict[str, Any]:
        """The config as ``config.json`` holds it (the default: every field)."""
        return dataclasses.asdict(self.cfg)

    def write_pretrained(self, directory: Path, card: dict[str, Any]) -> None:
        """Write the checkpoint's files into the (new) folder ``directory``; ``card``: the training record."""
        files.write_weights(directory, self.pretrained_state())
        files.write_config(directory, self.critic_name, self.config_dict(), card)

    def save_pretrained(self, save_directory: str | Path, *, card: dict[str, Any] | None = None,
                        push_to_hub: bool = False, repo_id: str | None = None, **hub_kwargs: Any) -> str | None:
        """Write the checkpoint into ``save_directory`` atomically (a sibling temp folder renamed into place; a
        full disk raises an ``OSError(ENOSPC)`` naming it), with the training record ``card`` (``None``:
        :attr:`card`); ``push_to_hub``: then upload it (as ``huggingface_hub`` does). ``hub_kwargs``: those of
        ``ModelHubMixin.save_pretrained`` (its ``config`` and ``model_card_kwargs`` are not used: the files
        are the model's own)."""
        record = dict(self.card if card is None else card)
        files.write_atomically(save_directory, lambda tmp: self.write_pretrained(tmp, record))
        if push_to_hub:
            push = {k: v for k, v in hub_kwargs.items() if k not in ("config", "model_card_kwargs")}
            return self.push_to_hub(repo_id or Path(save_directory).name, **push)
        return None

    def _save_pretrained(self, save_directory: Path) -> None:  # ModelHubMixin.push_to_hub saves through here too
        self.write_pretrained(Path(save_directory), dict(self.card))

    # -- loading -------------------------------------------------------------------------------------------
    @classmethod
    def _from_pretrained(cls, *, model_id: str, revision: str | None = None, cache_dir: str | None = None,
                         force_download: bool = False, local_files_only: bool = False,
                         token: str | bool | None = None, overrides: dict[str, Any] | None = None,
                         **kwargs: Any) -> PretrainedCritic:
        directory = files.resolve(model_id, revision, cache_dir=cache_dir, force_download=force_download,
                                  local_files_only=local_files_only, token=token)
        return cls.load_pretrained(directory, overrides=overrides, **kwargs)

    @classmethod
    def load_pretrained(cls, directory: str | Path, overrides: dict[str, Any] | None = None,
                        **kwargs: Any) -> PretrainedCritic:
        """The model of the checkpoint folder ``directory`` (``from_pretrained`` after resolving a hub id), its
        config's fields replaced by ``overrides``; ``kwargs`` go to ``__init__``."""
        config = cls.check_pretrained(directory)
        model = cls(cls.config_from(config, overrides, directory), **kwargs)
        state = files.read_weights(directory)
        try:
            model.load_state_dict(state)
        except RuntimeError as exc:
            raise ValueError(f"checkpoint {directory} does not fit {cls.__name__}: {exc}") from exc
        model.card = dict(config.get("training", {}))
        return model

    @classmethod
    def config_from(cls, config: dict[str, Any], overrides: dict[str, Any] | None = None,
                    directory: str | Path = "") -> Any:
        """The :attr:`config_class` instance of a ``config.json`` (its fields; entries of other fields are left
        out), with ``overrides``; a ``ValueError`` names an override that is not a field."""
        fields = {f.name for f in dataclasses.fields(cls.config_class)}
        unknown = sorted(set(overrides or {}) - fields)
        if unknown:
            raise ValueError(f"{', '.join(unknown)} cannot be set on checkpoint {directory} ({cls.critic_name}): "
                             f"{cls.config_class.__name__} has no such field")
        return cls.config_class(**{**{k: v for k, v in config.items() if k in fields}, **(overrides or {})})

    @classmethod
    def check_pretrained(cls, directory: str | Path) -> dict[str, Any]:
        """The ``config.json`` of ``directory`` when it is a checkpoint of this critic that can be used: both
        files there, the critic named, finite tensors; a ``FileNotFoundError`` or ``ValueError`` says what is
        wrong otherwise (before any work: ``evaluate-critic`` calls it in its checks)."""
        files.check_files(directory, f"a {cls.critic_name} checkpoint")
        config = files.read_config(directory)
        found = files.critic_of_config(config)
        if found != cls.critic_name:
            raise ValueError(f"{directory} is a checkpoint of critic {found!r}, not of {cls.critic_name!r}")
        files.check_finite_weights(directory)
        return config
