"""Contract tests over every registered critic: build from defaults, key and shape, save and reload."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from marl_vlcm.critics import WorldInfo, critic_config_class, critic_names, make_critic
from marl_vlcm.keys import ACTION, DONE, OBSERVATION, STATE, STATE_VALUE, TERMINATED

# a real world's sizes with synthetic metadata and data: critics read the world only through WorldInfo
WORLD = WorldInfo(name="offroad-3ag", n_agents=3, obs_dim=46, state_dim=9, action_dim=2, discrete=False,
                  time_limit=100, prompt=lambda seed: f"Three robots cross the terrain (episode {seed}).")
SMALL = {"vlcm": {"horizon": 4, "bev_resolution": 64}}
# the settings of each registered critic that change what its forward computes (the VLCM's modes)
VARIANTS = {"vlcm": {"frozen": {"mode": "frozen"}, "head": {"mode": "head"}, "lora": {"mode": "lora"},
                     "lora-top1": {"mode": "lora", "lora_layers": 1}}}
CRITICS = [pytest.param(name, variant, id=f"{name}-{variant}" if variant else name)
           for name in critic_names() for variant in VARIANTS.get(name, {None: {}})]


def config(name: str, variant: str | None = None):
    cls = critic_config_class(name)
    cfg = cls(**SMALL.get(name, {}), **VARIANTS.get(name, {}).get(variant, {}))
    if name == "vlcm":
        cfg.model.gat_hidden, cfg.model.gat_heads = 32, 2
    return cfg


def step_keys(g: torch.Generator, shape: tuple[int, ...]) -> dict:
    n = WORLD.n_agents
    return {STATE: torch.randn(*shape, WORLD.state_dim, generator=g),
            OBSERVATION: torch.randn(*shape, n, WORLD.obs_dim, generator=g),
            "frame": torch.randint(0, 256, (*shape, 64, 64, 3), generator=g, dtype=torch.uint8),
            "adjacency": torch.randint(0, 2, (*shape, n, n), generator=g, dtype=torch.uint8),
            "world_seed": torch.full((*shape, 1), 7, dtype=torch.int64),
            "step_count": torch.randint(0, 50, (*shape, 1), generator=g)}


def batch(*shape: int) -> TensorDict:
    """A synthetic ``[E, T]`` rollout carrying every key a registered critic reads; episodes end at
    step 2 of env 0 (a reset inside the batch)."""
    g = torch.Generator().manual_seed(0)
    done = torch.zeros(*shape, 1, dtype=torch.bool)
    done[0, 2] = True
    return TensorDict({**step_keys(g, shape), ACTION: torch.rand(*shape, WORLD.n_agents, 2, generator=g) * 2 - 1,
                       "next": {**step_keys(g, shape), DONE: done, TERMINATED: done.clone()}}, batch_size=list(shape))


@pytest.mark.parametrize(("name", "variant"), CRITICS)
def test_critic_contract(name: str, variant: str | None) -> None:
    """MAPPO's use of a critic: ``estimate_values`` once per batch, then ``forward`` on minibatches (with
    gradient, as in the loss: values equal to the batch's before any update)."""
    critic = make_critic(config(name, variant), WORLD)
    td = critic.estimate_values(batch(2, 6))
    assert td[STATE_VALUE].shape == td["next", *STATE_VALUE].shape == (2, 6, WORLD.n_agents, 1)
    assert not td[STATE_VALUE].requires_grad
    flat = td.reshape(-1)
    minibatch = flat[torch.tensor([0, 5, 7, 11])].exclude(STATE_VALUE)
    assert set(critic.in_keys) <= set(minibatch.keys(True))
    out = critic(minibatch)
    assert out[STATE_VALUE].shape == (4, WORLD.n_agents, 1)
    torch.testing.assert_close(out[STATE_VALUE], flat[STATE_VALUE][torch.tensor([0, 5, 7, 11])], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize(("name", "variant"), CRITICS)
def test_critic_state_dict_round_trip(name: str, variant: str | None) -> None:
    torch.manual_seed(0)
    critic = make_critic(config(name, variant), WORLD)
    torch.manual_seed(1)
    other = make_critic(config(name, variant), WORLD)
    other.load_state_dict(critic.state_dict())
    a, b = critic.estimate_values(batch(2, 6)), other.estimate_values(batch(2, 6))
    torch.testing.assert_close(a[STATE_VALUE], b[STATE_VALUE])


def test_unknown_critic_lists_valid_ones() -> None:
    with pytest.raises(ValueError, match="valid critics: mlp, vlcm"):
        critic_config_class("vlm")
