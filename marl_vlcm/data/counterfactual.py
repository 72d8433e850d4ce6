"""Counterfactual returns: a recorded trajectory's return under another prompt of its world's family.

An episode of a world with task constraints stores each step's reward decomposed into the base term and
the term of every constraint (``reward_terms (n, T, K)``, names ``meta["reward_terms"]``, ``"base"``
first) and the prompt of each constraint (``meta["prompts"]``). The reward it would have earned under
constraint ``c`` is ``base + term_c`` (``base`` alone under ``"none"``): the same states and actions, so
the return of any clip under any prompt of the family is exact.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from marl_vlcm.data.episodes import Episode

NONE = "none"
DECOMPOSITION_ATOL = 1e-4  # float32 terms summed against the float32 recorded reward


def has_reward_terms(episode: Episode) -> bool:
    """Whether the episode stores its decomposed rewards (worlds with task constraints do)."""
    return episode.reward_terms is not None


def recorded_constraint(episode: Episode) -> str:
    """The constraint the episode was collected under (``"none"`` for a world without constraints)."""
    return str(episode.meta.get("world_config", {}).get("constraint", NONE))


def constraint_family(episode: Episode) -> list[str]:
    """Every constraint whose return the episode determines: ``"none"`` then the stored terms' names."""
    if not has_reward_terms(episode):
        return [recorded_constraint(episode)]
    return [NONE, *episode.meta["reward_terms"][1:]]


def _check(episode: Episode, constraint: str) -> None:
    family = constraint_family(episode)
    if constraint not in family:
        raise ValueError(f"constraint={constraint!r} is invalid for episode {episode.meta.get('key', '?')!r}: "
                         f"valid choices: {', '.join(family)}")


def constraint_rewards(episode: Episode, constraint: str) -> np.ndarray:
    """``(n, T)`` float64 per-agent rewards of the episode's trajectory under ``constraint``."""
    _check(episode, constraint)
    if not has_reward_terms(episode):
        return episode.rewards.astype(np.float64)
    terms = episode.reward_terms.astype(np.float64)
    names = episode.meta["reward_terms"]
    base = terms[..., 0]
    return base if constraint == NONE else base + terms[..., names.index(constraint)]


def team_rewards_under(episode: Episode, constraint: str) -> np.ndarray:
    """``(T,)`` team reward (mean over valid agents, as :meth:`Episode.team_rewards`) under ``constraint``."""
    agents = episode.mask.any(-1)
    return constraint_rewards(episode, constraint)[agents].mean(0)


def clip_return(episode: Episode, t: int, constraint: str, gamma: float, horizon: int | None = None) -> float:
    """Discounted team return from step ``t`` under ``constraint``: to the episode's end (``horizon=None``,
    the clip's Monte-Carlo target) or over ``horizon`` steps."""
    if not 0 <= t < episode.steps:
        raise IndexError(f"step {t} outside the episode's {episode.steps} steps")
    rewards = team_rewards_under(episode, constraint)[t:None if horizon is None else t + horizon]
    return float(np.sum(rewards * gamma ** np.arange(len(rewards))))


def discounted_returns_under(episode: Episode, constraint: str, gamma: float) -> np.ndarray:
    """``(T,)`` discounted team return from every step under ``constraint``."""
    rewards = team_rewards_under(episode, constraint)
    out = np.zeros(len(rewards))
    running = 0.0
    for t in range(len(rewards) - 1, -1, -1):
        running = rewards[t] + gamma * running
        out[t] = running
    return out


def prompt_under(episode: Episode, constraint: str) -> str:
    """The prompt the episode's world states under ``constraint`` (same team, same goals)."""
    _check(episode, constraint)
    prompts = episode.meta.get("prompts")
    if prompts is None:
        return str(episode.meta["prompt"])
    return str(prompts[constraint])


def decomposition_error(episode: Episode) -> str | None:
    """Where the stored decomposition does not sum to the recorded reward (``None`` where it does, or where
    the episode stores none): base plus the recorded constraint's term against ``rewards``."""
    if not has_reward_terms(episode):
        return None
    constraint = recorded_constraint(episode)
    if constraint not in constraint_family(episode):
        return f"its constraint {constraint!r} has no stored term (terms: {episode.meta['reward_terms']})"
    gap = np.abs(constraint_rewards(episode, constraint) - episode.rewards.astype(np.float64))
    if gap.max() <= DECOMPOSITION_ATOL:
        return None
    agent, step = (int(i) for i in np.unravel_index(int(gap.argmax()), gap.shape))
    return (f"the reward terms (base + {constraint}) do not sum to the recorded reward: agent {agent}, step {step}: "
            f"{constraint_rewards(episode, constraint)[agent, step]:.6g} != {episode.rewards[agent, step]:.6g}")
