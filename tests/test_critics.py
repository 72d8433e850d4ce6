"""Contract tests over every registered critic: build from defaults, key and shape, save and reload; and over
every pretrained model: save_pretrained, from_pretrained, the values of dataset clips."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from marl_vlcm.critics import (
    WorldInfo,
    critic_config_class,
    critic_names,
    make_critic,
    pretrained_class,
    pretrained_names,
)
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


# the pretrained models of the registered critics, small
PRETRAINED_SMALL = {"mlp": {"inputs": "observations", "hidden": [16]}, "vlcm": {"gat_hidden": 32, "gat_heads": 2}}
CARD = {"convention": "causal", "horizon": 4, "gamma": 0.99, "actions": "previous", "target": "mc"}


@pytest.mark.parametrize("name", pretrained_names())
def test_pretrained_model_saves_reloads_and_values_clips(name: str, tiny_dataset, tmp_path) -> None:
    """The pretrained-critic contract over every registered critic that has one: ``save_pretrained`` writes a
    checkpoint that names its critic and passes its checks, ``from_pretrained`` reads it back (safetensors and
    JSON only), and both value a batch of the dataset's clips alike, ``[B]`` each."""
    from marl_vlcm.critics.checkpoint import checkpoint_critic
    from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips

    cls = pretrained_class(name)
    torch.manual_seed(0)
    model = cls(cls.config_class(**PRETRAINED_SMALL.get(name, {}))).eval()
    with torch.no_grad():  # off their init, so that a reload means something
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)
    model.save_pretrained(tmp_path / "checkpoint", card=CARD)
    assert checkpoint_critic(tmp_path / "checkpoint") == name
    cls.check_pretrained(tmp_path / "checkpoint")
    reloaded = cls.from_pretrained(tmp_path / "checkpoint").eval()
    assert reloaded.card["target"] == "mc" and reloaded.cfg == model.cfg
    settings = reloaded.clip_settings()
    config = ClipConfig(**settings, bootstrap=False, shuffle_buffer=0, clips_per_episode=2, frames=cls.reads_frames)
    clips = collate_clips(list(ClipDataset(str(tiny_dataset("offroad-2ag")), config))[:3])
    with torch.no_grad():
        a, b = model.value_clips(clips.clone()), reloaded.value_clips(clips.clone())
    for key in ("value", "lower", "upper"):
        assert a[key].shape == (3,) and torch.isfinite(a[key]).all()
        torch.testing.assert_close(a[key], b[key])
    assert (a["lower"] < a["upper"]).all() == cls.interval  # an interval, or a value alone
