"""Contract tests over every registered critic: build from defaults, key and shape, save and reload."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from marl_vlcm.critics import WorldInfo, critic_config_class, critic_names, make_critic
from marl_vlcm.keys import STATE, STATE_VALUE

WORLD = WorldInfo(name="synthetic", n_agents=3, obs_dim=4, state_dim=9)


def batch(*shape: int) -> TensorDict:
    g = torch.Generator().manual_seed(0)
    return TensorDict({STATE: torch.randn(*shape, WORLD.state_dim, generator=g),
                       "next": {STATE: torch.randn(*shape, WORLD.state_dim, generator=g)}}, batch_size=list(shape))


@pytest.mark.parametrize("name", critic_names())
def test_critic_writes_state_value(name: str) -> None:
    critic = make_critic(critic_config_class(name)(), WORLD)
    for shape in ((5,), (2, 7)):
        td = critic(batch(*shape))
        assert td[STATE_VALUE].shape == (*shape, WORLD.n_agents, 1)
        assert set(critic.in_keys) <= set(td.keys(True))


@pytest.mark.parametrize("name", critic_names())
def test_estimate_values_writes_root_and_next(name: str) -> None:
    critic = make_critic(critic_config_class(name)(), WORLD)
    td = critic.estimate_values(batch(2, 6))
    assert td[STATE_VALUE].shape == td["next", *STATE_VALUE].shape == (2, 6, WORLD.n_agents, 1)
    assert not td[STATE_VALUE].requires_grad


@pytest.mark.parametrize("name", critic_names())
def test_critic_state_dict_round_trip(name: str) -> None:
    torch.manual_seed(0)
    critic = make_critic(critic_config_class(name)(), WORLD)
    torch.manual_seed(1)
    other = make_critic(critic_config_class(name)(), WORLD)
    other.load_state_dict(critic.state_dict())
    td = batch(4)
    torch.testing.assert_close(critic(td.clone())[STATE_VALUE], other(td.clone())[STATE_VALUE])


def test_unknown_critic_lists_valid_ones() -> None:
    with pytest.raises(ValueError, match="valid critics: mlp"):
        critic_config_class("vlm")
