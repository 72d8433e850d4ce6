"""The contract every marl-vlcm world meets, on top of PettingZoo's ``ParallelEnv``.

Agents are named ``agent_0 .. agent_{n-1}``. Besides the PettingZoo API a world provides what the
MA-VLCM dataset and critic read: the global ``state()``, the communication graph ``adjacency()``,
a language ``prompt`` and a BEV ``render()``.
"""

from __future__ import annotations

import abc
from typing import Any

import gymnasium
import numpy as np
from pettingzoo import ParallelEnv

MIN_RESOLUTION, MAX_RESOLUTION = 64, 384

_NUMBER_WORDS = ("zero", "one", "two", "three", "four", "five", "six", "seven", "eight", "nine", "ten",
                 "eleven", "twelve")


def number_word(k: int, capital: bool = False) -> str:
    """``3 -> "three"`` (digits beyond twelve), for prompts that read like the paper's examples."""
    word = _NUMBER_WORDS[k] if 0 <= k < len(_NUMBER_WORDS) else str(k)
    return word.capitalize() if capital else word


def check_resolution(resolution: Any) -> int:
    """Validate a BEV resolution in pixels (square frames)."""
    if not isinstance(resolution, (int, np.integer)) or isinstance(resolution, bool) \
            or not MIN_RESOLUTION <= resolution <= MAX_RESOLUTION:
        raise ValueError(f"resolution={resolution!r} is invalid: expected an int in "
                         f"[{MIN_RESOLUTION}, {MAX_RESOLUTION}]")
    return int(resolution)


def check_positive(name: str, value: Any, kind: type = int) -> Any:
    """Validate a strictly positive int or float override."""
    ok = isinstance(value, (int, float, np.number)) and not isinstance(value, bool) and value > 0
    if kind is int:
        ok = ok and float(value).is_integer()
    if not ok:
        raise ValueError(f"{name}={value!r} is invalid: expected a positive {kind.__name__}")
    return kind(value)


def distance_adjacency(positions: np.ndarray, radius: float) -> np.ndarray:
    """Symmetric {0,1} graph of agents within ``radius`` of each other; no self loops.

    Args:
        positions: ``(..., n, 2)`` agent positions.
        radius: communication radius in the same units.

    Returns:
        ``(..., n, n)`` uint8 adjacency with a zero diagonal.
    """
    diff = positions[..., :, None, :] - positions[..., None, :, :]
    adj = (np.square(diff).sum(-1) <= radius * radius).astype(np.uint8)
    n = positions.shape[-2]
    adj[..., np.arange(n), np.arange(n)] = 0
    return adj


class MultiAgentWorld(ParallelEnv):
    """Base class of the marl-vlcm worlds.

    Subclasses set ``possible_agents``, the spaces, ``state_space`` and implement
    ``reset``/``step``/``state``/``adjacency``/``render`` and the ``prompt`` property.
    ``infos[agent]["reward_components"]`` holds the named terms of that agent's reward.
    """

    metadata = {"render_modes": ["rgb_array"], "name": "marl_vlcm_world", "is_parallelizable": True}
    render_mode = "rgb_array"
    state_space: gymnasium.spaces.Box
    resolution: int

    @property
    def n_agents(self) -> int:
        return len(self.possible_agents)

    @property
    @abc.abstractmethod
    def prompt(self) -> str:
        """Natural-language task description; changes with the configuration."""

    @abc.abstractmethod
    def state(self) -> np.ndarray:
        """Global float32 state of fixed size per config (``state_space.shape``)."""

    @abc.abstractmethod
    def adjacency(self) -> np.ndarray:
        """``(n, n)`` uint8 symmetric communication graph ``A_t``, zero diagonal."""

    @abc.abstractmethod
    def render(self) -> np.ndarray:
        """BEV frame, uint8 ``(resolution, resolution, 3)``, deterministic, no display."""

    def observation_space(self, agent: str) -> gymnasium.Space:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> gymnasium.Space:
        return self.action_spaces[agent]
