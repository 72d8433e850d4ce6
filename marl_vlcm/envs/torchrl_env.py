"""Any marl-vlcm world as a TorchRL env, agents grouped under ``"agents"``."""

from __future__ import annotations

from typing import Any

from torchrl.envs import EnvBase
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from marl_vlcm.envs.base import MultiAgentWorld
from marl_vlcm.envs.registry import make

AGENTS_GROUP = "agents"


def to_torchrl(world: str | MultiAgentWorld, device: str = "cpu", seed: int | None = None,
               **overrides: Any) -> EnvBase:
    """Wrap a world (a registered name or an instance) with TorchRL's ``PettingZooWrapper``.

    The rollout tensordict carries ``("agents", "observation")``, ``("agents", "action")``,
    ``("agents", "reward")``, per-agent done flags and the global ``"state"``.
    """
    env = make(world, **overrides) if isinstance(world, str) else world
    if overrides and not isinstance(world, str):
        raise ValueError(f"overrides {sorted(overrides)} given with a built world; pass a name instead")
    return PettingZooWrapper(env, return_state=True, group_map={AGENTS_GROUP: list(env.possible_agents)},
                             categorical_actions=True, use_mask=False, seed=seed, device=device)
