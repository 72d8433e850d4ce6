"""Registering critics and worlds from a user's module: decorator and call forms, clear errors, plugins, and a
plugin critic that is pretrained and evaluated."""

from __future__ import annotations

from dataclasses import dataclass

import pytest
import torch
from torch import nn

from marl_vlcm import plugins
from marl_vlcm.critics import critic_config_class, critic_names, register_critic
from marl_vlcm.critics import registry as critic_registry
from marl_vlcm.critics.base import Critic
from marl_vlcm.critics.pretrained import PretrainedCritic
from marl_vlcm.envs import names, register
from marl_vlcm.envs import registry as world_registry
from marl_vlcm.keys import OBSERVATION, STATE_VALUE


@pytest.fixture(autouse=True)
def clean_registries(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setattr(critic_registry, "CRITICS", dict(critic_registry.CRITICS))
    monkeypatch.setattr(world_registry, "_REGISTRY", dict(world_registry._REGISTRY))


@dataclass
class ToyConfig:
    name: str = "toy"
    lr: float = 1e-3


def test_register_critic_by_call_and_by_decorator() -> None:
    register_critic("toy", ToyConfig, "marl_vlcm.critics.mlp.model:MlpCritic")
    assert "toy" in critic_names() and critic_config_class("toy") is ToyConfig

    @dataclass
    class OtherConfig:
        name: str = "other"

    @register_critic("other", OtherConfig)
    class Other:
        """A critic class that only needs to be the one the decorator registers."""

    assert critic_registry._load(critic_registry.CRITICS["other"][1]) is Other


def test_register_critic_refuses_taken_names_and_mismatched_configs() -> None:
    with pytest.raises(ValueError, match="'mlp' is already registered"):
        register_critic("mlp", ToyConfig, object)
    with pytest.raises(ValueError, match="name: str = 'toy2'"):
        register_critic("toy2", ToyConfig, object)


def test_register_world_by_decorator() -> None:
    @register("toy-world", "marl_vlcm.envs.rware.config:RwareConfig", n_agents=3)
    class ToyWorld:
        def __init__(self, config) -> None:
            self.config = config

    assert "toy-world" in names()
    assert world_registry.make("toy-world").config.n_agents == 3
    with pytest.raises(ValueError, match="already registered"):
        register("toy-world", "marl_vlcm.envs.rware.config:RwareConfig", ToyWorld)


def test_plugins_from_the_environment(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    (tmp_path / "my_toy_plugin.py").write_text(
        "from dataclasses import dataclass\nfrom marl_vlcm.critics import register_critic\n"
        "@dataclass\nclass C:\n    name: str = 'plugged'\n    lr: float = 1e-3\n"
        "register_critic('plugged', C, 'marl_vlcm.critics.mlp.model:MlpCritic')\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv(plugins.ENV_VAR, "my_toy_plugin")
    assert "my_toy_plugin" in plugins.load_plugins() and "plugged" in critic_names()
    monkeypatch.setenv(plugins.ENV_VAR, "no_such_plugin_module")
    with pytest.raises(ImportError, match="'no_such_plugin_module'"):
        plugins.load_plugins()


# -- a plugin critic, pretrained and evaluated (the example of docs/extending.md) ------------------------------

@dataclass
class LinearCriticConfig:
    name: str = "linear"
    lr: float = 1e-3
    obs_width: int = 64  # observations are zero-padded to this width: one model for every world and team
    checkpoint: str | None = None  # a `marl-vlcm pretrain critic=linear` checkpoint to start from


class LinearValue(PretrainedCritic):
    """V = mean over agents of w . o_i + b, on the returns' scale: what a checkpoint holds."""

    critic_name = "linear"
    config_class = LinearCriticConfig

    def __init__(self, cfg: LinearCriticConfig) -> None:
        super().__init__(cfg)
        self.linear = nn.Linear(cfg.obs_width, 1)
        self.register_buffer("shift", torch.zeros(()))
        self.register_buffer("scale", torch.ones(()))

    def forward(self, obs: torch.Tensor, agent_mask: torch.Tensor | None = None) -> torch.Tensor:
        """``[*B]`` values of observations ``[*B, n, p]`` (``agent_mask [*B, n]``: the agents that exist)."""
        per_agent = self.linear(nn.functional.pad(obs.float(), (0, self.cfg.obs_width - obs.shape[-1]))).squeeze(-1)
        mask = torch.ones_like(per_agent) if agent_mask is None else agent_mask.float()
        return self.shift + self.scale * (per_agent * mask).sum(-1) / mask.sum(-1).clamp(min=1)

    def value_states(self, states):
        return self(states["obs"], states["agent_mask"])

    def set_value_statistics(self, mean: float, std: float) -> None:
        self.shift.fill_(mean)
        self.scale.fill_(std)


class LinearCritic(Critic):
    """MAPPO's critic: the value model on the agents' observations, one team value copied to every agent."""

    in_keys = [OBSERVATION]

    def __init__(self, cfg: LinearCriticConfig, world) -> None:
        super().__init__()
        self.n_agents = world.n_agents
        self.value = LinearValue.from_pretrained(cfg.checkpoint) if cfg.checkpoint else LinearValue(cfg)

    def forward(self, tensordict):
        value = self.value(tensordict.get(OBSERVATION))[..., None, None]  # [*B, 1, 1]
        tensordict.set(STATE_VALUE, value.expand(*value.shape[:-2], self.n_agents, 1))
        return tensordict


def test_a_plugin_critic_is_pretrained_and_evaluated(tiny_dataset, tmp_path, capsys: pytest.CaptureFixture) -> None:
    """The example critic of docs/extending.md, registered with its pretrained model and no recipe of its own:
    ``pretrain critic=linear`` fits it (the generic value fit, TD targets here), its checkpoint names it, and
    ``evaluate-critic checkpoint=<dir>`` finds it there and values the clips with it; MAPPO's critic starts from
    the same checkpoint; a rerun over the finished run is refused unless ``overwrite=true``."""
    import json

    from marl_vlcm import cli
    from marl_vlcm.critics import make_critic
    from marl_vlcm.critics.checkpoint import checkpoint_critic, read_weights
    from marl_vlcm.envs.torchrl_env import make_train_env, world_info

    register_critic("linear", LinearCriticConfig, LinearCritic, pretrained=LinearValue)
    data, run = tiny_dataset("offroad-2ag"), tmp_path / "pretrain"
    job = ["pretrain", "critic=linear", f"data=[{data}]", "target=td", "horizon=4", "steps=30", "batch_size=8",
           "critic.obs_width=48", f"run_dir={run}"]
    cli.main(job)
    summary = json.loads((run / "summary.json").read_text())
    assert summary["critic"] == "linear" and summary["steps"] == summary["history"][-1]["step"] == 30
    config = json.loads((run / "checkpoint" / "config.json").read_text())
    assert config["critic"] == checkpoint_critic(run / "checkpoint") == "linear" and config["obs_width"] == 48
    assert (config["training"]["target"], config["training"]["gamma"]) == ("td", 0.99)
    model = LinearValue.from_pretrained(run / "checkpoint")
    assert model.cfg.obs_width == 48 and float(model.scale) == pytest.approx(summary["return_std"])
    weights = read_weights(run / "checkpoint")
    assert all(torch.equal(model.state_dict()[k], v) for k, v in weights.items())

    out = tmp_path / "evaluation"
    cli.main(["evaluate-critic", f"checkpoint={run / 'checkpoint'}", "~splits", f"+splits={{id: [{data}]}}",
              "clips=4", "bootstrap_resamples=10", "adapt_episodes=[0, 1]", f"run_dir={out}"])
    results = json.loads((out / "evaluation.json").read_text())
    assert (results["critic"], results["kind"], results["interval"]) == ("linear", "linear", False)
    assert results["target"] == "td" and results["convention"] == "causal"
    figures = results["splits"]["id"]["families"]["offroad"]
    assert figures["clips"] == 4 and torch.isfinite(torch.tensor(figures["mse"]))
    assert (out / "table.md").read_text().startswith("linear critic (causal clips; no interval")

    env = make_train_env("offroad-2ag", 2, seed=0, max_steps=10, map_size=24)
    critic = make_critic(LinearCriticConfig(checkpoint=str(run / "checkpoint")),
                         world_info(env, "offroad-2ag", {"max_steps": 10, "map_size": 24}))
    assert all(torch.equal(critic.value.state_dict()[k], v) for k, v in weights.items())

    capsys.readouterr()
    with pytest.raises(SystemExit):
        cli.main([*job, "seed=1"])
    assert "holds a finished `marl-vlcm pretrain` run (summary.json, checkpoint); rerun with overwrite=true" in \
        capsys.readouterr().err
    cli.main([*job, "seed=1", "overwrite=true"])
    assert json.loads((run / "summary.json").read_text())["seed"] == 1


def test_a_pretrained_model_that_values_nothing_is_refused_when_defined() -> None:
    """The contract of ``PretrainedCritic``: a subclass values single states or clips; one that overrides
    neither is a ``TypeError`` at its definition, not at its first valuation."""
    with pytest.raises(TypeError, match="Mute implements neither value_states nor value_clips"):
        type("Mute", (PretrainedCritic,), {"critic_name": "mute"})
