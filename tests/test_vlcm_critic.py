"""``critic=vlcm``: the pretrained MA-VLCM inside MAPPO (frame cache, causal windows, modes, refusals)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import pytest
import torch

from marl_vlcm import cli
from marl_vlcm.critics import make_critic
from marl_vlcm.critics.checkpoint import load_trainable_state
from marl_vlcm.critics.vlcm.config import VlcmCriticConfig
from marl_vlcm.envs.torchrl_env import make_train_env, world_info
from marl_vlcm.keys import STATE_VALUE, VALUE_TARGET

SMALL_MODEL = ["model.gat_hidden=32", "model.gat_heads=2"]
SMALL_CRITIC = [f"critic.{o}" for o in SMALL_MODEL]  # the same, for a critic without a checkpoint
TINY_TRAIN = ["total_frames=160", "frames_per_batch=80", "env.num_envs=4", "env.max_steps=10", "logger.wandb=false",
              "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "eval.episodes=0"]


@pytest.fixture(scope="module")
def pretrained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A tiny MA-VLCM pretrained for two steps on causal clips with previous actions (offroad-3ag)."""
    root = tmp_path_factory.mktemp("vlcm-critic")
    data = root / "data"
    cli.main(["collect", "env=offroad-3ag", f"out_dir={data}", "episodes=4", "+overrides.max_steps=10",
              "+overrides.map_size=24", "pilot_episodes=0", "levels=[{name: random, kind: random}, {name: expert}]"])
    run = root / "pretrain"
    cli.main(["pretrain", f"data.train=[{data}]", f"run_dir={run}", "data.clip.horizon=4", "data.workers=0",
              "batch_size=4", "micro_batch=2", "steps=2", "stats_clips=16", "logger.wandb=false", *SMALL_MODEL])
    return run / "checkpoint"


@pytest.fixture(scope="module")
def pretrained_lora(pretrained: Path) -> Path:
    """The same, with LoRA adapters (in the checkpoint)."""
    run = pretrained.parent.parent / "pretrain-lora"
    cli.main(["pretrain", f"data.train=[{pretrained.parent.parent / 'data'}]", f"run_dir={run}", "model.adapters=lora",
              "data.clip.horizon=4", "data.workers=0", "batch_size=4", "micro_batch=2", "steps=2", "stats_clips=16",
              "logger.wandb=false", *SMALL_MODEL])
    return run / "checkpoint"


def test_lora_checkpoint_serves_frozen_and_lora_critics(pretrained_lora: Path) -> None:
    saved = load_trainable_state(pretrained_lora)
    adapters = [k for k in saved if "lora_" in k]
    assert adapters
    env, frozen = critic_for("offroad-3ag", pretrained_lora, mode="frozen")
    assert not any(p.requires_grad for p in frozen.parameters())
    weights = dict(frozen.model.named_parameters())
    assert all(torch.equal(weights[k], saved[k]) for k in adapters)  # its adapters, loaded (and merged)
    _, tuned = critic_for("offroad-3ag", pretrained_lora, mode="lora")
    trainable = {n for n, p in tuned.model.named_parameters() if p.requires_grad}
    assert set(adapters) <= trainable
    rollout = env.rollout(6, break_when_any_done=False)
    values = frozen.estimate_values(rollout.clone())["vlcm", "value"]
    torch.testing.assert_close(tuned.estimate_values(rollout.clone())["vlcm", "value"], values, atol=1e-5, rtol=1e-5)


def critic_for(name: str, checkpoint: Path | None = None, mode: str = "frozen", **env_overrides):
    env = make_train_env(name, 2, seed=0, bev_resolution=64, **env_overrides)
    cfg = VlcmCriticConfig(checkpoint=str(checkpoint) if checkpoint else None, mode=mode, horizon=4)
    cfg.model.gat_hidden, cfg.model.gat_heads = 32, 2
    return env, make_critic(cfg, world_info(env, name, env_overrides))


@pytest.mark.parametrize("name", ["offroad-3ag", "rware-tiny-2ag"])
def test_cached_values_equal_naive_ones(name: str, pretrained: Path) -> None:
    env, critic = critic_for(name, pretrained if name.startswith("offroad") else None, max_steps=6)
    rollout = env.rollout(11, break_when_any_done=False)  # resets inside the batch (max_steps 6)
    assert rollout["next", "done"].any()
    critic.estimate_values(rollout)
    torch.testing.assert_close(critic.naive_values(rollout), rollout["vlcm", "value"], atol=1e-5, rtol=1e-5)
    assert rollout[STATE_VALUE].shape == (2, 11, env.observation_spec["agents", "observation"].shape[-2], 1)


def test_batched_values_equal_naive_ones_for_root_and_next_states() -> None:
    """The optimised path (vectorised layout, each frame encoded once, windows batched by prompt length and
    cut after their longest window, the LM's last layer at the <OBS> tokens only) against the plain one, on
    a batch with episodes of many lengths: short last windows, windows of one state, several prompts."""
    env, critic = critic_for("offroad-3ag", max_steps=7)
    critic.cfg.window_batch = 3
    rollout = env.rollout(13, break_when_any_done=False)
    rollout["next", "done"][0, 3] = True  # an episode of 4 states inside env 0's first one
    critic.estimate_values(rollout)
    assert len(set(critic._windows.get_non_tensor("prompt"))) > 1
    lengths = critic._windows["valid"].sum(1)
    assert 1 in lengths.tolist() and lengths.min() < lengths.max() == critic.horizon
    torch.testing.assert_close(critic.naive_values(rollout), rollout["vlcm", "value"], atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(critic.naive_values(rollout, which="next"), rollout["next", *STATE_VALUE][..., 0, 0],
                               atol=1e-5, rtol=1e-5)


def test_last_layer_at_positions_equals_the_full_forward() -> None:
    """``Backbone.hidden_states_at``'s short path (the LM's last layer at the read positions only) equals
    the model's own forward gathered there; a padded batch takes the full forward."""
    from marl_vlcm.critics.vlcm.backbones import load_backbone

    backbone = load_backbone("tiny")
    g = torch.Generator().manual_seed(0)
    embeds = torch.randn(3, 40, backbone.hidden_size, generator=g)
    positions = torch.tensor([[4, 17, 39], [0, 20, 30], [1, 2, 3]])
    mask = torch.ones(3, 40, dtype=torch.long)
    position_ids = torch.arange(40).expand(3, -1)
    assert backbone._last_layer_at_positions(mask)
    full = backbone.hidden_states(embeds, mask, position_ids)
    expected = torch.gather(full, 1, positions[..., None].expand(-1, -1, full.shape[-1]))
    torch.testing.assert_close(backbone.hidden_states_at(embeds, mask, position_ids, positions), expected,
                               atol=1e-5, rtol=1e-5)
    mask[0, :5] = 0
    assert not backbone._last_layer_at_positions(mask)
    position_ids = (mask.cumsum(-1) - 1).clamp(min=0)
    full = backbone.hidden_states(embeds, mask, position_ids)
    torch.testing.assert_close(backbone.hidden_states_at(embeds, mask, position_ids, positions),
                               torch.gather(full, 1, positions[..., None].expand(-1, -1, full.shape[-1])))


def test_windows_never_cross_episode_boundaries() -> None:
    env, critic = critic_for("offroad-3ag", max_steps=5)
    rollout = env.rollout(10, break_when_any_done=False)  # episodes: steps 0-4 and 5-9 of each env
    critic.estimate_values(rollout)
    windows = rollout["vlcm", "window"]
    assert not (set(windows[:, :5].flatten().tolist()) & set(windows[:, 5:].flatten().tolist()))
    after = rollout["vlcm", "value"][:, 5:].clone()
    changed = rollout.clone()
    changed["frame"][:, :5] = 255 - changed["frame"][:, :5]  # the first episode only
    changed["agents", "observation"][:, :5] += 1.0
    changed["next", "frame"][:, :5] = 0
    critic.estimate_values(changed)
    torch.testing.assert_close(changed["vlcm", "value"][:, 5:], after)
    assert not torch.allclose(changed["vlcm", "value"][:, :5], rollout["vlcm", "value"][:, :5])


def test_values_depend_on_the_past_only() -> None:
    env, critic = critic_for("offroad-3ag", max_steps=50)
    rollout = env.rollout(8, break_when_any_done=False)
    critic.estimate_values(rollout)
    before = rollout["vlcm", "value"].clone()
    changed = rollout.clone()
    changed["frame"][:, 6:] = 0
    changed["agents", "observation"][:, 6:] = 0
    critic.estimate_values(changed)
    torch.testing.assert_close(changed["vlcm", "value"][:, :6], before[:, :6])


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_train_with_frozen_vlcm_keeps_it_bit_identical(pretrained: Path, tmp_path: Path, precision: str) -> None:
    run_dir = tmp_path / "frozen"
    cli.main(["train", "env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={pretrained}", f"run_dir={run_dir}",
              f"precision={precision}", *TINY_TRAIN])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 160 and "train/loss_critic" in summary["curve"][-1]
    learner = torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]
    saved = load_trainable_state(pretrained)
    for key, value in saved.items():
        assert torch.equal(learner[f"critic.model.{key}"], value), key
    assert not any(".backbone." in key for key in learner)  # frozen backbone weights are not saved
    cli.main(["train", "env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={pretrained}", f"run_dir={run_dir}",
              f"precision={precision}", *TINY_TRAIN, "total_frames=240", "resume=true"])  # loads without them
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 240


@pytest.mark.parametrize(("precision", "rnn"), [("fp32", False), ("bf16", True)])
def test_train_with_lora_vlcm_tunes_adapters_and_heads(pretrained: Path, tmp_path: Path, precision: str,
                                                       rnn: bool) -> None:
    run_dir = tmp_path / "lora"
    actor = ["actor.rnn=true", "algorithm.chunk_length=5"] if rnn else []  # minibatches of rollout chunks
    cli.main(["train", "env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={pretrained}", "critic.mode=lora",
              f"run_dir={run_dir}", f"precision={precision}", *TINY_TRAIN, *actor])
    learner = torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]
    saved = load_trainable_state(pretrained)
    head = next(k for k in learner if k.endswith("model.value_head.weight"))
    assert not torch.equal(learner[head], saved["value_head.weight"])
    adapters = [k for k in learner if "lora_B" in k]
    assert adapters and any(learner[k].abs().sum() > 0 for k in adapters)  # B starts at zero
    assert not any(".backbone." in k and "lora_" not in k for k in learner)


def test_bad_critic_settings_are_refused(pretrained: Path, tmp_path: Path) -> None:
    env = make_train_env("offroad-3ag", 2, bev_resolution=64)
    world = world_info(env, "offroad-3ag")
    card = json.loads((pretrained / "config.json").read_text())
    forward = tmp_path / "forward"
    shutil.copytree(pretrained, forward)
    (forward / "config.json").write_text(json.dumps({**card, "convention": "forward"}))
    with pytest.raises(ValueError, match="trained on 'forward' clips: those read the H frames after a step"):
        make_critic(VlcmCriticConfig(checkpoint=str(forward)), world)
    (forward / "config.json").write_text(json.dumps({**card, "actions": "current"}))
    with pytest.raises(ValueError, match="must not see a_t"):
        make_critic(VlcmCriticConfig(checkpoint=str(forward)), world)
    with pytest.raises(ValueError, match="algorithm.value_norm=true is invalid with critic=vlcm"):
        cli_train_error(pretrained, ["algorithm.value_norm=true"])
    with pytest.raises(ValueError, match="algorithm.gamma=0.9 is invalid"):
        cli_train_error(pretrained, ["algorithm.gamma=0.9"])
    with pytest.raises(ValueError, match="renders no BEV frames"):
        make_train_env("vmas/balance", 2, bev_resolution=64)
    with pytest.raises(ValueError, match="critic.mode='full' is invalid for critic=vlcm; valid: frozen, head, lora"):
        VlcmCriticConfig(mode="full")
    assert train_config(pretrained, []).algorithm.value_norm is False  # critic=vlcm turns it off by itself


def train_config(checkpoint: Path, overrides: list[str]):
    """The ``train`` config Hydra composes for ``critic=vlcm critic.checkpoint=...`` and ``overrides``."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from marl_vlcm.jobs import train

    cli._register(train)
    args = ["env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={checkpoint}", "run_dir=/tmp/unused",
            *TINY_TRAIN, *overrides]
    with initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3"):
        return OmegaConf.to_object(compose("train", overrides=args))


def cli_train_error(checkpoint: Path, overrides: list[str]) -> None:
    """Build the trainer directly (Hydra would turn the error into an exit code)."""
    from marl_vlcm.jobs import train

    train.Trainer(train_config(checkpoint, overrides))


def modes_critic(name: str, mode: str, checkpoint: Path | None = None, **cfg_overrides):
    """A critic of ``mode`` on two envs of ``name`` whose episodes end inside an 11-step rollout."""
    env = make_train_env(name, 2, seed=0, bev_resolution=64, max_steps=6)
    cfg = VlcmCriticConfig(checkpoint=str(checkpoint) if checkpoint else None, mode=mode, horizon=4, **cfg_overrides)
    cfg.model.gat_hidden, cfg.model.gat_heads = 32, 2
    critic = make_critic(cfg, world_info(env, name, {"max_steps": 6}))
    rollout = env.rollout(11, break_when_any_done=False)
    assert rollout["next", "done"].any()
    return critic, rollout


def test_head_mode_trains_the_heads_on_kept_features(pretrained: Path) -> None:
    critic, rollout = modes_critic("offroad-3ag", "head", pretrained)
    trainable = {n for n, p in critic.named_parameters() if p.requires_grad}
    assert trainable == {f"model.{head}.{p}" for head in ("value_head", "interval_head") for p in ("weight", "bias")}
    critic.estimate_values(rollout)
    assert rollout["vlcm", "features"].shape[:2] == (2, 11)
    flat = rollout.reshape(-1)
    minibatch = flat[torch.arange(0, 22, 3)].select(*critic.in_keys)
    value = critic(minibatch)[STATE_VALUE]  # with gradient: the head on the kept features
    assert value.requires_grad
    torch.testing.assert_close(value.detach(), flat[STATE_VALUE][torch.arange(0, 22, 3)], atol=1e-5, rtol=1e-5)
    value.sum().backward()
    assert critic.model.value_head.weight.grad.abs().sum() > 0
    assert critic.model.interval_head.weight.grad is None and critic.model.obs_proj.weight.grad is None
    # the interval head: its pinball loss against the value targets, from the same kept features
    minibatch.set(VALUE_TARGET, value.detach() + 1.0)
    critic.zero_grad(set_to_none=True)
    loss = critic.auxiliary_loss(minibatch)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    assert critic.model.interval_head.weight.grad.abs().sum() > 0 and critic.model.value_head.weight.grad is None


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_train_with_head_mode_tunes_the_heads_only(pretrained: Path, tmp_path: Path, precision: str) -> None:
    run_dir = tmp_path / "head"
    cli.main(["train", "env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={pretrained}", "critic.mode=head",
              f"run_dir={run_dir}", f"precision={precision}", *TINY_TRAIN])
    learner = torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]
    saved = load_trainable_state(pretrained)
    for key in ("value_head.weight", "interval_head.weight"):  # tuned
        assert not torch.equal(learner[f"critic.model.{key}"], saved[key]), key
    for key in ("obs_proj.weight", "obs_token"):  # frozen: as pretrained
        assert torch.equal(learner[f"critic.model.{key}"], saved[key]), key
    assert not any(".backbone." in key for key in learner)  # frozen backbone weights are not saved
    assert "train/loss_critic_auxiliary" in json.loads((run_dir / "summary.json").read_text())["curve"][-1]
    cli.main(["train", "env=offroad-3ag", "critic=vlcm", f"critic.checkpoint={pretrained}", "critic.mode=head",
              f"run_dir={run_dir}", f"precision={precision}", *TINY_TRAIN, "total_frames=240", "resume=true"])
    resumed = torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 240
    assert not torch.equal(resumed["critic.model.value_head.weight"], learner["critic.model.value_head.weight"])


def randomise_adapters(critic) -> None:
    """Nonzero LoRA B matrices (they start at zero), so gradients reach every adapter matrix."""
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for name, param in critic.named_parameters():
            if "lora_B" in name:
                param.copy_(torch.randn(param.shape, generator=g) * 0.1)


@pytest.mark.parametrize("name", ["offroad-3ag", "rware-tiny-2ag"])
def test_top_layer_lora_from_kept_hidden_states_equals_the_full_recompute(name: str) -> None:
    """``critic.lora_layers=1``: adapters in the top LM layer only; the loss's values, and the gradients of
    the adapters and heads, from the hidden states the valuation pass kept equal those of every layer
    recomputed, on a minibatch with episode ends and resets inside (and, on Offroad, prompts of several
    lengths, left-padded into one batch)."""
    critic, rollout = modes_critic(name, "lora", lora_layers=1)
    depth = critic.model.lm_layers
    adapters = [n for n, p in critic.named_parameters() if "lora_" in n]
    assert adapters and all(f"language_model.layers.{depth - 1}." in n for n in adapters)
    trainable = {n.split(".")[1] for n, p in critic.named_parameters() if p.requires_grad}
    assert trainable == {"backbone", "value_head", "interval_head"}  # the graph and <OBS> embedding frozen
    assert critic.layer_cache and critic.first_tuned_layer == depth - 1
    randomise_adapters(critic)
    critic.estimate_values(rollout)
    assert critic._layers["hidden"].shape[0] == critic._windows.batch_size[0]
    flat = rollout.reshape(-1)
    index = torch.arange(22)  # both envs' states: episode ends and resets inside
    assert flat["next", "done"][index].any()
    lengths = {len(critic.model.prompt_ids(p)) for p in critic._windows.get_non_tensor("prompt")}
    assert len(lengths) > 1 or name.startswith("rware")  # Offroad: prompts of several lengths share a batch
    target = torch.randn(22, generator=torch.Generator().manual_seed(2))

    def loss_and_grads(cached: bool) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        critic.layer_cache = cached
        critic.zero_grad(set_to_none=True)
        value = critic(flat[index].select(*critic.in_keys))[STATE_VALUE][:, 0, 0]
        loss = torch.nn.functional.smooth_l1_loss(value, target)
        loss.backward()
        return loss.detach(), {n: p.grad.clone() for n, p in critic.named_parameters() if p.grad is not None}

    loss, grads = loss_and_grads(True)
    full_loss, full_grads = loss_and_grads(False)
    torch.testing.assert_close(loss, full_loss, atol=1e-6, rtol=1e-5)
    assert set(grads) == set(full_grads) and any("lora_A" in n for n in grads)
    for key in grads:
        torch.testing.assert_close(grads[key], full_grads[key], atol=1e-6, rtol=1e-4, msg=key)
    critic.layer_cache = True
    with torch.enable_grad():  # values with gradient equal the batch's values before any update
        value = critic(flat[index].select(*critic.in_keys))[STATE_VALUE]
    torch.testing.assert_close(value.detach(), flat[STATE_VALUE][index], atol=1e-5, rtol=1e-5)


def test_lora_layer_settings_are_checked() -> None:
    with pytest.raises(ValueError, match="critic.train_graph=true is invalid with critic.lora_layers=1"):
        modes_critic("offroad-3ag", "lora", lora_layers=1, train_graph=True)
    with pytest.raises(ValueError, match="lora_layers=3 is invalid for a language model of 2 layers; valid: 1..2"):
        modes_critic("offroad-3ag", "lora", lora_layers=3)
    with pytest.raises(ValueError, match="read in critic.mode=lora only"):
        VlcmCriticConfig(mode="head", lora_layers=1)
    with pytest.raises(ValueError, match="critic.attn_implementation='flash' is invalid"):
        VlcmCriticConfig(attn_implementation="flash")


def test_lora_in_every_layer_with_a_frozen_graph_keeps_the_embeddings() -> None:
    """``critic.train_graph=false`` with adapters everywhere: the kept hidden states are the LM's input
    embeddings, and values with gradient from them equal the batch's."""
    critic, rollout = modes_critic("offroad-3ag", "lora", train_graph=False)
    assert critic.first_tuned_layer == 0 and critic.layer_cache
    critic.estimate_values(rollout)
    flat = rollout.reshape(-1)
    value = critic(flat[torch.arange(22)].select(*critic.in_keys))[STATE_VALUE]
    torch.testing.assert_close(value.detach(), flat[STATE_VALUE], atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("chunk", [3, 5])
def test_windows_line_up_with_recurrent_chunks(chunk: int) -> None:
    """With chunk-length minibatches (a recurrent actor), no window spans two blocks of chunks, every
    chunk lies in one block, and so MAPPO's chunk minibatches recompute each window once per epoch."""
    from marl_vlcm.algorithms.mappo import minibatch_indices

    env = make_train_env("rware-tiny-2ag", 2, seed=0, bev_resolution=64, max_steps=7)
    cfg = VlcmCriticConfig(mode="lora", horizon=4, lora_layers=1)
    cfg.model.gat_hidden, cfg.model.gat_heads = 32, 2
    critic = make_critic(cfg, world_info(env, "rware-tiny-2ag", {"max_steps": 7}))
    critic.set_sequence_chunks(chunk)
    rollout = env.rollout(15, break_when_any_done=False)
    critic.estimate_values(rollout)
    blocks, windows = critic.minibatch_groups(rollout), rollout["vlcm", "window"]
    chunks = blocks.reshape(-1, chunk)
    assert (chunks == chunks[:, :1]).all()
    for window in windows.unique():
        assert len(blocks[windows == window].unique()) == 1
    computed = [windows.reshape(-1, chunk)[part].unique() for part in
                minibatch_indices(chunks.shape[0], 3, torch.Generator().manual_seed(0), chunks[:, 0])]
    assert sum(len(c) for c in computed) == len(torch.cat(computed).unique()) == len(windows.unique())


def test_train_with_top_layer_lora_on_rware_with_a_gru(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """MAPPO with a GRU actor and ``critic.lora_layers=1`` on RWARE: trains the top layer's adapters, and
    computes each window once per epoch (one epoch here)."""
    from marl_vlcm.critics.vlcm.critic import VlcmCritic

    computed: list[list[int]] = []
    inner_estimate, inner_window = VlcmCritic.estimate_values, VlcmCritic._window_values

    def estimate(self, batch):
        computed.append([])
        return inner_estimate(self, batch)

    def window_values(self, window, position):
        computed[-1].extend(window.unique().tolist())
        return inner_window(self, window, position)

    monkeypatch.setattr(VlcmCritic, "estimate_values", estimate)
    monkeypatch.setattr(VlcmCritic, "_window_values", window_values)
    run_dir = tmp_path / "lora1"
    cli.main(["train", "env=rware-tiny-2ag", "critic=vlcm", "critic.mode=lora", "critic.lora_layers=1",
              "critic.horizon=4", f"run_dir={run_dir}", "actor.rnn=true", "algorithm.chunk_length=5", *SMALL_CRITIC,
              *TINY_TRAIN])
    assert computed and all(len(c) == len(set(c)) > 0 for c in computed)
    learner = torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]
    adapters = [k for k in learner if "lora_B" in k]
    assert adapters and all("language_model.layers.1." in k for k in adapters)
    assert any(learner[k].abs().sum() > 0 for k in adapters)
