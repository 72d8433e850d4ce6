"""The learned centralized critic: ``V(state)`` (or ``V(observations)``) for every agent.

``critic.checkpoint=DIR`` starts it from a ``marl-vlcm pretrain critic=mlp`` (``pretrain-mlp``) checkpoint:
``config.json`` (the architecture and how it was trained) and ``model.safetensors`` (weights only: loading
runs no code). :class:`ObservationValueNet` is the MLP's pretrained model (what ``evaluate-critic`` values clips
with), an MLP on the env's state one a checkpoint may also hold (:func:`save_pretrained`).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
from torch import nn

from marl_vlcm.critics import checkpoint as files
from marl_vlcm.critics.base import Critic
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.pretrained import PretrainedCritic
from marl_vlcm.envs.info import WorldInfo
from marl_vlcm.keys import OBSERVATION, STATE, STATE_VALUE
from marl_vlcm.nn import activation_class, mlp

STEP_COUNT = "step_count"
TIME_LEFT_SCALE = 500.0  # as the MA-VLCM's node features: steps left / 500, capped at 1
# MlpCriticConfig fields a checkpoint fixes (the rest, e.g. ``lr``, stay the run's own)
ARCHITECTURE = ("hidden", "activation", "per_agent_heads", "orthogonal_init", "inputs", "obs_width", "families",
                "time_left", "constraints")


class ObservationValueNet(PretrainedCritic):
    """Team-size-invariant value of a team from its agents' observations (a Deep Sets MLP): the MLP's
    pretrained model.

    Per agent: ``[o^i zero-padded to obs_width, one-hot world family, min(time_left / 500, 1)]`` (and the
    one-hot code of the task constraint among ``constraints``, when the config lists some),
    standardised with per-family statistics (buffers set by pretraining), through ``mlp(hidden)``; the
    agent embeddings are averaged and a linear head gives the value in normalised units, returned as
    ``head * value_scale + value_shift`` (the return's own scale).
    """

    critic_name = "mlp"
    config_class = MlpCriticConfig

    def __init__(self, cfg: MlpCriticConfig) -> None:
        super().__init__(cfg)
        if cfg.inputs != "observations":
            raise ValueError(f"critic.inputs={cfg.inputs!r}: the MLP's pretrained model reads the agents' "
                             "observations (critic.inputs=observations); an MLP on the env's state values no clip "
                             "of the dataset, which records no state")
        if not cfg.hidden:
            raise ValueError("critic.hidden=[] is invalid with critic.inputs=observations: expected >= 1 layer")
        self.obs_width, self.families, self.time_left = cfg.obs_width, list(cfg.families), cfg.time_left
        self.constraints = list(cfg.constraints)
        self.in_dim = cfg.obs_width + len(cfg.families) + int(cfg.time_left) + len(self.constraints)
        gain = 1.0 if cfg.orthogonal_init else None
        self.encoder = nn.Sequential(mlp(self.in_dim, cfg.hidden[:-1], cfg.hidden[-1], cfg.activation, gain),
                                     activation_class(cfg.activation)())
        self.head = mlp(cfg.hidden[-1], [], 1, cfg.activation, gain)
        self.register_buffer("feature_mean", torch.zeros(len(cfg.families), self.in_dim))
        self.register_buffer("feature_std", torch.ones(len(cfg.families), self.in_dim))
        self.register_buffer("value_shift", torch.zeros(()))
        self.register_buffer("value_scale", torch.ones(()))

    def family_index(self, family: str) -> int:
        if family not in self.families:
            raise ValueError(f"world family {family!r} is not one of this critic's families {self.families}")
        return self.families.index(family)

    def features(self, obs: torch.Tensor, family: int, time_left: torch.Tensor | None,
                 constraint: str | None = None) -> torch.Tensor:
        """``[*B, n, in_dim]`` raw node features of ``obs [*B, n, p]`` (``time_left [*B]`` in steps;
        ``constraint``: the task constraint whose code the features carry, ``None``: an all-zero code)."""
        if obs.shape[-1] > self.obs_width:
            raise ValueError(f"observations of width {obs.shape[-1]} exceed critic.obs_width={self.obs_width}")
        parts = [nn.functional.pad(obs.float(), (0, self.obs_width - obs.shape[-1]))]
        onehot = torch.zeros(len(self.families), device=obs.device)
        onehot[family] = 1.0
        parts.append(onehot.expand(*obs.shape[:-1], -1))
        if self.time_left:
            if time_left is None:
                raise ValueError("this critic reads the steps left before the time limit (critic.time_left=true)")
            left = (time_left.float() / TIME_LEFT_SCALE).clamp(0.0, 1.0)
            parts.append(left[..., None, None].expand(*obs.shape[:-1], 1))
        if self.constraints:
            code = torch.zeros(len(self.constraints), device=obs.device)
            if constraint is not None:
                if constraint not in self.constraints:
                    raise ValueError(f"constraint {constraint!r} is not one of this critic's {self.constraints}")
                code[self.constraints.index(constraint)] = 1.0
            parts.append(code.expand(*obs.shape[:-1], -1))
        return torch.cat(parts, -1)

    def forward(self, features: torch.Tensor, family: int, agent_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``[*B]`` values of ``features [*B, n, in_dim]`` (``agent_mask [*B, n]``: the agents that exist)."""
        x = (features - self.feature_mean[family]) / self.feature_std[family]
        h = self.encoder(x)
        if agent_mask is None:
            pooled = h.mean(-2)
        else:
            weight = agent_mask.to(h.dtype)[..., None]
            pooled = (h * weight).sum(-2) / weight.sum(-2).clamp(min=1.0)
        return self.head(pooled).squeeze(-1) * self.value_scale + self.value_shift

    # -- the pretrained-critic contract ------------------------------------------------------------------
    def value_states(self, states) -> torch.Tensor:
        """``[B]`` values of dataset states (:func:`~marl_vlcm.critics.pretrained.states_at`): from the
        observations and the steps left, and for a ``constraints`` critic the code of the constraint each
        state's prompt states (none for a prompt that states none)."""
        from marl_vlcm.envs.info import world_family
        from marl_vlcm.envs.offroad.constraints import constraint_of_prompt

        prompts, worlds = states.get_non_tensor("prompt"), states.get_non_tensor("world")
        obs, left, agents = states["obs"], states["time_left"], states["agent_mask"]
        values = []
        for b in range(states.batch_size[0]):
            family = self.family_index(world_family(worlds[b]))
            code = constraint_of_prompt(prompts[b]) if self.constraints else None
            values.append(self(self.features(obs[b], family, left[b], code), family, agents[b]))
        return torch.stack(values)

    def set_value_statistics(self, mean: float, std: float) -> None:
        self.value_shift.fill_(mean)
        self.value_scale.fill_(std)

    def clip_settings(self) -> dict[str, Any]:
        """One step per clip, with its own action (which it does not read), at the training discount."""
        return {**super().clip_settings(), "actions": "current"}

    def describe(self) -> dict[str, Any]:
        return {"kind": "mlp-observations" + ("+constraint-code" if self.constraints else "")}

    def config_dict(self) -> dict[str, Any]:
        """The architecture fields (:data:`ARCHITECTURE`): a checkpoint fixes these, not the run's ``lr``."""
        return {k: getattr(self.cfg, k) for k in ARCHITECTURE}

    @classmethod
    def check_pretrained(cls, directory: str | Path) -> dict[str, Any]:
        config = files.read_checkpoint_config(directory)
        if config.get("inputs") != "observations":
            raise ValueError(f"{directory} holds an MLP on the env's state (inputs={config.get('inputs')!r}): it "
                             "values no clip of the dataset, which records the agents' observations only")
        files.check_finite_weights(directory)
        return config


class MlpCritic(Critic):
    """``inputs=state``: reads ``"state"`` ``[*B, state_dim]``; ``inputs=observations``: reads
    ``("agents", "observation")`` ``[*B, n, obs_dim]`` (and ``"step_count"`` with ``time_left``); writes
    ``("agents", "state_value")`` ``[*B, n, 1]``."""

    def __init__(self, cfg: MlpCriticConfig, world: WorldInfo) -> None:
        super().__init__()
        weights = None
        if cfg.checkpoint is not None:
            saved, weights = load_pretrained(cfg.checkpoint)
            cfg = dataclasses.replace(cfg, **{k: saved[k] for k in ARCHITECTURE if k in saved})
        self.cfg, self.n_agents = cfg, world.n_agents
        if cfg.inputs == "state":
            self.in_keys = [STATE]
            out = world.n_agents if cfg.per_agent_heads else 1
            self.net = mlp(world.state_dim, cfg.hidden, out, cfg.activation,
                           out_gain=1.0 if cfg.orthogonal_init else None)
        else:
            self.net = ObservationValueNet(cfg)
            self.family = self.net.family_index(world.family)
            self.in_keys = [OBSERVATION, STEP_COUNT] if cfg.time_left else [OBSERVATION]
            if cfg.time_left and world.time_limit is None:
                raise ValueError(f"critic.time_left=true needs the world's time limit; env={world.name!r} "
                                 "declares none (use a marl-vlcm world or critic.time_left=false)")
            self.time_limit = world.time_limit
            self.constraint = dict(world.overrides).get("constraint", "none") if cfg.constraints else None
        if weights is not None:
            try:
                self.net.load_state_dict(weights)
            except RuntimeError as exc:
                raise ValueError(f"critic.checkpoint={cfg.checkpoint} does not fit env={world.name!r} "
                                 f"(state_dim={world.state_dim}): {exc}") from exc
        if cfg.mode != "full":  # head: the last linear layer trains; frozen: nothing
            self.net.requires_grad_(False)
            if cfg.mode == "head":
                last_linear(self.net).requires_grad_(True)

    def check_algorithm(self, algorithm) -> None:
        from marl_vlcm.critics.modes import PRETRAINED_SCALE

        if self.cfg.mode in PRETRAINED_SCALE and algorithm.value_norm:
            raise ValueError(f"algorithm.value_norm=true is invalid with critic.mode={self.cfg.mode}: the pretrained "
                             "critic predicts returns on its pretraining scale, which PopArt normalisation would "
                             "misread; set algorithm.value_norm=false")

    def forward(self, tensordict):
        if self.cfg.inputs == "state":
            value = self.net(tensordict.get(STATE)).unsqueeze(-1)  # [*B, out, 1]
        else:
            left = None
            if self.cfg.time_left:
                left = self.time_limit - tensordict.get(STEP_COUNT).squeeze(-1)
            obs = tensordict.get(OBSERVATION)
            value = self.net(self.net.features(obs, self.family, left, self.constraint), self.family)[..., None, None]
        tensordict.set(STATE_VALUE, value.expand(*value.shape[:-2], self.n_agents, 1))
        return tensordict


def last_linear(net: nn.Module) -> nn.Linear:
    """The last linear layer of an MLP critic's network (``critic.mode=head`` trains it alone)."""
    return [m for m in net.modules() if isinstance(m, nn.Linear)][-1]


def save_pretrained(directory: str | Path, net: nn.Module, cfg: MlpCriticConfig, training: dict[str, Any]) -> Path:
    """Write a checkpoint of ``net`` (an :class:`ObservationValueNet`, or the MLP of an ``inputs=state``
    critic) atomically: ``config.json`` (the architecture fields of ``cfg``, ``"critic": "mlp"`` and
    ``training``) and ``model.safetensors`` (:mod:`marl_vlcm.critics.checkpoint`)."""
    if isinstance(net, ObservationValueNet):
        net.save_pretrained(directory, card=training)
        return Path(directory)

    def write(tmp: Path) -> None:
        files.write_weights(tmp, net.state_dict())
        files.write_config(tmp, "mlp", {k: getattr(cfg, k) for k in ARCHITECTURE}, training)

    return files.write_atomically(directory, write)


def load_pretrained(directory: str | Path) -> tuple[dict[str, Any], dict[str, torch.Tensor]]:
    """``(config, state_dict)`` of a :func:`save_pretrained` directory (safetensors: no code runs)."""
    return files.read_checkpoint_config(directory), files.read_weights(directory)
