"""Scripted experts with suboptimality knobs, for datasets that span many levels of optimality."""

from __future__ import annotations

import importlib
from dataclasses import dataclass
from typing import Any, Protocol

from marl_vlcm.envs.base import MultiAgentWorld


@dataclass
class ExpertKnobs:
    """Suboptimality knobs (the paper's): all zero gives the best expert.

    Attributes:
        action_noise: noise on the commands (std of Gaussian noise on normalised continuous
            commands; for discrete worlds the probability of replacing the action by a neighbour one).
        epsilon: probability per agent and step of a uniformly random action.
        miss_goal_prob: probability per agent and episode of deliberately never completing its goal.
        collision_prob: probability per agent and step of steering toward the nearest other agent.
        obey_constraint: plan for the world's task constraint (e.g. Offroad's ``avoid_rough``); false gives the
            same expert blind to it, which drives as if the constraint were ``none`` (worlds without
            constraints ignore it).
    """

    action_noise: float = 0.0
    epsilon: float = 0.0
    miss_goal_prob: float = 0.0
    collision_prob: float = 0.0
    obey_constraint: bool = True

    def __post_init__(self) -> None:
        for name in ("epsilon", "miss_goal_prob", "collision_prob"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value!r} is invalid: expected a probability in [0, 1]")
        if not isinstance(self.obey_constraint, bool):
            raise ValueError(f"obey_constraint={self.obey_constraint!r} is invalid: expected a bool (true or false)")
        if self.action_noise < 0:
            raise ValueError(f"action_noise={self.action_noise!r} is invalid: expected >= 0")


class Expert(Protocol):
    """A scripted team policy: ``reset`` at each episode start, then ``act`` once per step."""

    def reset(self, seed: int | None = None) -> None: ...

    def act(self) -> dict[str, Any]: ...


_EXPERTS = {
    "RwareWorld": "marl_vlcm.envs.rware.expert:RwareExpert",
    "OffroadWorld": "marl_vlcm.envs.offroad.expert:OffroadExpert",
}


def make_expert(env: MultiAgentWorld, knobs: ExpertKnobs | None = None, seed: int = 0) -> Expert:
    """The scripted expert for ``env`` (bound to it), with the given knobs.

    Call ``expert.reset(seed)`` right after ``env.reset(...)``, then ``env.step(expert.act())``.
    """
    kind = type(env).__name__
    if kind not in _EXPERTS:
        raise ValueError(f"no expert for world type {kind!r}; valid: {', '.join(_EXPERTS)}")
    module, attr = _EXPERTS[kind].split(":")
    return getattr(importlib.import_module(module), attr)(env, knobs or ExpertKnobs(), seed)
