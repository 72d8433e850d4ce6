"""The pretrained-MLP control critic: ``marl-vlcm pretrain critic=mlp`` (``pretrain-mlp``) on a tiny dataset, its
checkpoint (config.json + safetensors) loaded by ``critic=mlp critic.checkpoint=...`` on teams of any size."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch

from marl_vlcm import cli
from marl_vlcm.algorithms.mappo import MappoConfig
from marl_vlcm.critics import make_critic
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.critics.mlp.model import ObservationValueNet, load_pretrained, save_pretrained
from marl_vlcm.envs.torchrl_env import make_train_env, world_info
from marl_vlcm.keys import STATE_VALUE

from conftest import fails, tree

PRETRAIN_MLP = ["target=mc", "steps=300", "batch_size=32", "critic.hidden=[32,32]"]


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory, tiny_dataset) -> Path:
    root = tmp_path_factory.mktemp("mlp-pretrained")
    data = tiny_dataset("offroad-2ag")
    cli.main(["pretrain-mlp", f"data=[{data}]", *PRETRAIN_MLP, f"run_dir={root / 'run'}"])
    return root / "run"


def test_pretrain_critic_mlp_is_pretrain_mlp(pretrained: Path, tiny_dataset, tmp_path: Path) -> None:
    """``marl-vlcm pretrain critic=mlp`` is the ``pretrain-mlp`` job under the registry's name: the same keys,
    the same run (bit for bit), a checkpoint that names its critic."""
    from marl_vlcm.critics.checkpoint import checkpoint_critic

    run = tmp_path / "run"
    cli.main(["pretrain", "critic=mlp", f"data=[{tiny_dataset('offroad-2ag')}]", *PRETRAIN_MLP, f"run_dir={run}"])
    a, b = load_pretrained(pretrained / "checkpoint")[1], load_pretrained(run / "checkpoint")[1]
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    assert checkpoint_critic(run / "checkpoint") == "mlp"
    assert json.loads((run / "summary.json").read_text())["history"] == \
        json.loads((pretrained / "summary.json").read_text())["history"]
    reloaded = ObservationValueNet.from_pretrained(run / "checkpoint")
    assert all(torch.equal(reloaded.state_dict()[k], v) for k, v in b.items()) and reloaded.card["target"] == "mc"


def test_pretraining_fits_the_dataset_returns_and_saves_a_code_free_checkpoint(pretrained: Path) -> None:
    summary = json.loads((pretrained / "summary.json").read_text())
    assert summary["states"] == 40 and summary["target"] == "mc" and summary["gamma"] == 0.99
    assert summary["ev_mc"] > 0.5 and summary["spearman_mc"] > 0.5  # 40 states, 300 steps: it fits them
    config, weights = load_pretrained(pretrained / "checkpoint")
    assert config["inputs"] == "observations" and config["hidden"] == [32, 32]
    assert all(isinstance(v, torch.Tensor) for v in weights.values())


@pytest.mark.parametrize("env_name", ["offroad-2ag", "offroad-3ag"])
def test_critic_loads_the_checkpoint_on_any_team_size(pretrained: Path, env_name: str) -> None:
    env = make_train_env(env_name, 2, seed=0, max_steps=10, map_size=24)
    world = world_info(env, env_name, {"max_steps": 10, "map_size": 24})
    critic = make_critic(MlpCriticConfig(checkpoint=str(pretrained / "checkpoint")), world)  # hidden: the checkpoint's
    _, weights = load_pretrained(pretrained / "checkpoint")
    assert all(torch.equal(critic.net.state_dict()[k], v) for k, v in weights.items())
    rollout = env.rollout(5, break_when_any_done=False)
    values = critic.estimate_values(rollout)[STATE_VALUE]
    assert values.shape == (2, 5, world.n_agents, 1) and torch.isfinite(values).all()
    assert values.std() > 0  # observations and time left move the value


def test_train_runs_with_the_pretrained_critic(pretrained: Path, tmp_path: Path) -> None:
    run = tmp_path / "train"
    cli.main(["train", "env=offroad-2ag", "critic=mlp", f"critic.checkpoint={pretrained / 'checkpoint'}",
              "total_frames=40", "frames_per_batch=40", "env.num_envs=2", "env.max_steps=10",
              "+env.overrides.map_size=24",
              "logger.wandb=false", "eval.episodes=0", "algorithm.minibatches=2", f"run_dir={run}"])
    curve = json.loads((run / "summary.json").read_text())["curve"]
    assert {"train/value_ev_mc", "train/value_spearman_mc", "train/value_mc_fraction"} <= set(curve[0])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_frozen_pretrained_critic_trains_nothing(pretrained: Path, tmp_path: Path, precision: str) -> None:
    """``critic.mode=frozen``: MAPPO keeps the checkpoint's weights bit for bit in either precision (the
    frozen control of a frozen MA-VLCM); it needs a checkpoint and unnormalised values."""
    run = tmp_path / "train"
    args = ["train", "env=offroad-2ag", "critic=mlp", f"critic.checkpoint={pretrained / 'checkpoint'}",
            "critic.mode=frozen", f"precision={precision}", "total_frames=40", "frames_per_batch=40", "env.num_envs=2",
            "env.max_steps=10", "+env.overrides.map_size=24", "logger.wandb=false", "eval.episodes=0",
            "algorithm.minibatches=2"]
    cli.main([*args, "algorithm.value_norm=false", f"run_dir={run}"])
    learner = torch.load(run / "checkpoint.pt", weights_only=True)["learner"]
    _, weights = load_pretrained(pretrained / "checkpoint")
    assert all(torch.equal(learner[f"critic.net.{k}"], v) for k, v in weights.items())
    env = make_train_env("offroad-2ag", 2, seed=0, max_steps=10, map_size=24)
    critic = make_critic(MlpCriticConfig(checkpoint=str(pretrained / "checkpoint"), mode="frozen"),
                         world_info(env, "offroad-2ag", {"max_steps": 10, "map_size": 24}))
    with pytest.raises(ValueError, match="algorithm.value_norm=true is invalid with critic.mode=frozen"):
        critic.check_algorithm(MappoConfig(value_norm=True))
    with pytest.raises(ValueError, match="critic.mode=frozen needs critic.checkpoint"):
        MlpCriticConfig(mode="frozen")
    with pytest.warns(DeprecationWarning, match="critic.frozen=true is critic.mode=frozen"):  # the older word
        assert MlpCriticConfig(checkpoint="x", frozen=True).mode == "frozen"
    with pytest.raises(ValueError, match="critic.mode='lora' is invalid for critic=mlp; valid: full, head, frozen"):
        MlpCriticConfig(checkpoint="x", mode="lora")


def test_head_mode_trains_the_last_layer_only(pretrained: Path) -> None:
    env = make_train_env("offroad-2ag", 2, seed=0, max_steps=10, map_size=24)
    critic = make_critic(MlpCriticConfig(checkpoint=str(pretrained / "checkpoint"), mode="head"),
                         world_info(env, "offroad-2ag", {"max_steps": 10, "map_size": 24}))
    assert {n for n, p in critic.named_parameters() if p.requires_grad} == {"net.head.0.weight", "net.head.0.bias"}


def test_a_checkpoint_that_does_not_fit_is_refused(tmp_path: Path) -> None:
    env = make_train_env("offroad-2ag", 1, seed=0, map_size=24)
    world = world_info(env, "offroad-2ag", {"map_size": 24})
    state_cfg = MlpCriticConfig(hidden=[8])
    wrong = torch.nn.Sequential(torch.nn.Linear(world.state_dim + 1, 8), torch.nn.Tanh(), torch.nn.Linear(8, 1))
    save_pretrained(tmp_path / "wrong", wrong, state_cfg, {})
    with pytest.raises(ValueError, match="does not fit env='offroad-2ag'"):
        make_critic(MlpCriticConfig(checkpoint=str(tmp_path / "wrong")), world)
    with pytest.raises(FileNotFoundError, match="missing config.json, model.safetensors"):
        make_critic(MlpCriticConfig(checkpoint=str(tmp_path / "nothing")), world)
    net = ObservationValueNet(MlpCriticConfig(inputs="observations", families=["rware"]))
    with pytest.raises(ValueError, match="family 'offroad' is not one of"):
        net.family_index("offroad")


def test_pretrain_mlp_needs_data_and_observation_inputs() -> None:
    from marl_vlcm.critics.mlp.pretrain import MlpPretrainConfig, resolve

    with pytest.raises(ValueError, match="needs data=\\[DIR, ...\\] or like="):
        resolve(MlpPretrainConfig())
    with pytest.raises(ValueError, match="critic.inputs='state' is invalid for pretrain-mlp"):
        MlpPretrainConfig(critic=MlpCriticConfig(inputs="state"))


def vlcm_card(path: Path, data: Path) -> Path:
    """A folder with an MA-VLCM card (all that ``like=`` reads): trained on ``data``, gamma 0.9, 4 steps, mc."""
    from marl_vlcm.critics.checkpoint import FORMAT, FORMAT_VERSION

    path.mkdir(parents=True)
    (path / "config.json").write_text(json.dumps({"format": FORMAT, "format_version": FORMAT_VERSION, "gamma": 0.9,
                                                  "horizon": 4, "target": "mc", "data": {"train": [str(data)]}}))
    return path


def test_like_copies_the_card_and_the_command_s_own_values_win(tiny_dataset, tmp_path: Path) -> None:
    """``like=`` fills data, gamma, horizon and target from the card; each one the command sets is the run's,
    and summary.json, the checkpoint's training record and config.yaml say what ran."""
    import shutil

    from omegaconf import OmegaConf

    data = tiny_dataset("offroad-2ag")
    card = vlcm_card(tmp_path / "vlcm", data)
    other = Path(shutil.copytree(data, tmp_path / "other-data"))  # the same episodes at another path
    tiny = ["steps=4", "batch_size=8", "critic.hidden=[8]"]
    cli.main(["pretrain-mlp", f"like={card}", *tiny, f"run_dir={tmp_path / 'inherited'}"])
    inherited = json.loads((tmp_path / "inherited" / "summary.json").read_text())
    assert (inherited["gamma"], inherited["horizon"], inherited["target"]) == (0.9, 4, "mc")
    assert inherited["data"] == [str(data)]
    cli.main(["pretrain-mlp", f"like={card}", f"data=[{other}]", "gamma=0.5", "horizon=2", "target=td", *tiny,
              f"run_dir={tmp_path / 'given'}"])
    given = json.loads((tmp_path / "given" / "summary.json").read_text())
    assert (given["gamma"], given["horizon"], given["target"], given["data"]) == (0.5, 2, "td", [str(other)])
    assert set(given["set_by"].values()) == {"command"} and set(inherited["set_by"].values()) == {"like"}
    assert given["differs_from_like"]["gamma"] == {"like": 0.9, "command": 0.5}
    assert given["history"] != inherited["history"]  # another target: other losses
    training = load_pretrained(tmp_path / "given" / "checkpoint")[0]["training"]
    assert (training["gamma"], training["horizon"], training["target"]) == (0.5, 2, "td")
    saved = OmegaConf.load(tmp_path / "given" / "config.yaml")
    assert (saved.gamma, saved.horizon, saved.target) == (0.5, 2, "td")


@pytest.mark.faults
def test_a_finished_pretrain_mlp_run_is_not_overwritten(dataset: Path, tmp_path: Path,
                                                       capsys: pytest.CaptureFixture) -> None:
    run_dir = tmp_path / "mlp"
    job = ["pretrain-mlp", f"data=[{dataset}]", "target=mc", "steps=2", "batch_size=4", "critic.hidden=[8]",
           f"run_dir={run_dir}"]
    cli.main(job)
    before = tree(run_dir)
    fails([*job, "seed=4"], capsys, r"holds a finished `marl-vlcm pretrain-mlp` run \(summary.json, checkpoint\); "
                                    r"rerun with overwrite=true")
    assert tree(run_dir) == before
    cli.main([*job, "seed=4", "overwrite=true"])
    assert json.loads((run_dir / "summary.json").read_text())["seed"] == 4
