"""The MA-VLCM model, its losses, checkpoints, trainer (EMA, resume, DDP) and evaluation."""

from __future__ import annotations

import dataclasses
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from tensordict import NonTensorStack, TensorDict

from marl_vlcm import cli
from marl_vlcm.critics.checkpoint import load_trainable_state
from marl_vlcm.critics.vlcm import losses
from marl_vlcm.critics.vlcm.backbones import load_backbone, save_tiny
from marl_vlcm.critics.vlcm.config import model_config
from marl_vlcm.critics.vlcm.model import (
    GraphEncoder,
    VisionLanguageCritic,
    VlcmModelConfig,
    clip_values,
    is_lora_target,
    load_critic,
    save_critic,
    trainable_parameters,
)
from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips
from marl_vlcm.jobs.evaluate_critic import value_metrics

ROOT = Path(__file__).resolve().parents[1]
SMALL = {"gat_hidden": 32, "gat_heads": 2}


@pytest.fixture(scope="module")
def backbone_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return save_tiny(tmp_path_factory.mktemp("tiny") / "backbone")


@pytest.fixture(scope="module")
def data(tiny_dataset) -> Path:
    return tiny_dataset("offroad-2ag")


@pytest.fixture(scope="module")
def batch(data: Path) -> TensorDict:
    clips = list(ClipDataset(str(data),
                             ClipConfig(horizon=6, convention="causal", clips_per_episode=2, shuffle_buffer=0)))
    return collate_clips(clips[:4])


def model(adapters: str = "none", backbone: str = "tiny", **kw) -> VisionLanguageCritic:
    torch.manual_seed(0)
    return VisionLanguageCritic(VlcmModelConfig(backbone=backbone, adapters=adapters, **SMALL, **kw)).eval()


def test_offline_loading_path_matches_in_memory_model(backbone_dir: Path) -> None:
    """The tiny backbone saved with ``save_pretrained`` loads by path (the hub-id code path) to the same
    outputs as the one built in memory (both from seed 0)."""
    frames = torch.randint(0, 255, (3, 3, 80, 80), dtype=torch.uint8)  # resized to 64 px in torch
    loaded = load_backbone(str(backbone_dir), local_only=True)
    built = load_backbone("tiny")
    assert loaded.image_size == 64
    assert loaded.tokenizer("Two agents").input_ids == built.tokenizer("Two agents").input_ids
    torch.testing.assert_close(loaded.frame_tokens(frames), built.frame_tokens(frames))
    assert loaded.frame_tokens(frames).shape == (3, 16, 64)
    embeds = built.embed(torch.tensor([[5, 6, 7]]))
    torch.testing.assert_close(loaded.hidden_states(embeds), built.hidden_states(embeds))
    with pytest.raises(ValueError, match="unknown backbone 'nope'; valid: tiny, tiny-4tok, llava-onevision-0.5b"):
        load_backbone("nope")


def test_tiny_4tok_has_a_quarter_of_the_visual_tokens(tmp_path: Path, batch: TensorDict) -> None:
    """``tiny-4tok`` (16 px patches) gives 4 tokens per 64 px frame, loads by path like ``tiny``, values a
    clip batch, and a checkpoint of it does not load onto ``tiny``'s vision tower."""
    frames = torch.randint(0, 255, (3, 3, 64, 64), dtype=torch.uint8)
    built = load_backbone("tiny-4tok")
    loaded = load_backbone(str(save_tiny(tmp_path / "backbone", name="tiny-4tok")), local_only=True)
    assert built.frame_tokens(frames).shape == (3, 4, 64)
    torch.testing.assert_close(loaded.frame_tokens(frames), built.frame_tokens(frames))
    critic = model(backbone="tiny-4tok")
    with torch.no_grad():
        assert torch.isfinite(critic(batch)["value"]).all()
    save_critic(tmp_path / "ckpt", critic, {"convention": "causal", "horizon": 6, "gamma": 0.99, "step": 0})
    assert load_critic(tmp_path / "ckpt")[0].cfg.backbone == "tiny-4tok"
    with pytest.raises(ValueError, match="was trained on backbone"):
        load_critic(tmp_path / "ckpt", backbone=load_backbone("tiny"))


@pytest.mark.parametrize("mode", ["none", "lora"])
def test_only_intended_parameters_train(mode: str) -> None:
    critic = model(mode)
    counts = trainable_parameters(critic)
    assert "backbone" not in counts
    assert ("lora" in counts) == (mode == "lora")
    for name, param in critic.backbone.named_parameters():
        assert param.requires_grad == ("lora_" in name), name
    if mode == "lora":  # every adapted module is an attention/MLP projection of the vision tower or the LM
        adapted = {n.rsplit(".lora_", 1)[0] for n, _ in critic.backbone.named_parameters() if "lora_" in n}
        assert adapted and all(is_lora_target(n) for n in adapted)
        assert any("vision_tower" in n for n in adapted) and any("language_model" in n for n in adapted)
        assert not any(is_lora_target(n) for n, _ in critic.named_modules() if not n.startswith("backbone"))
        r = critic.cfg.lora_rank
        expected = sum(r * (m.in_features + m.out_features) for n, m in critic.backbone.named_modules()
                       if hasattr(m, "base_layer") and isinstance(m.base_layer, torch.nn.Linear))
        assert counts["lora"] == expected


def test_per_step_values_equal_truncated_clips(batch: TensorDict) -> None:
    """The causal LM: the value at step k of one forward equals the value of the clip cut after step k."""
    critic = model()
    full = batch[:2].clone()
    full["valid"][:] = True  # compare on fully valid clips
    with torch.no_grad():
        values = critic(full)["value"]
        for k in (0, 2, 5):
            cut = TensorDict({key: full[key][:, :k + 1]
                              for key in ("obs", "actions", "adjacency", "valid", "time_left", "frames")},
                             batch_size=[2])
            for key in ("agent_mask", "obs_mask", "action_mask"):
                cut[key] = full[key]
            for key in ("prompt", "world"):
                cut[key] = NonTensorStack.from_list(list(full[key]))
            torch.testing.assert_close(critic(cut)["value"][:, -1], values[:, k], atol=1e-5, rtol=1e-5)


def test_padded_steps_and_masked_agents_have_no_influence(batch: TensorDict) -> None:
    critic = model()
    with torch.no_grad():
        reference = clip_values(critic(batch), batch["value_index"])["value"]
        noisy = batch.clone()
        invalid = ~noisy["valid"]
        noisy["frames"][invalid] = 255
        noisy["obs"][invalid] = 7.0
        assert torch.allclose(clip_values(critic(noisy), noisy["value_index"])["value"], reference, atol=1e-5)
        # steps after a clip's end (a critic window cut by a reset) are left unmasked: still no influence
        ended = batch[:2].clone()
        ended["valid"][:] = True
        ended["valid"][:, -2:] = False
        noisy = ended.clone()
        noisy["frames"][:, -2:] = 255
        noisy["obs"][:, -2:] = 7.0
        torch.testing.assert_close(critic(noisy)["value"][:, :-2], critic(ended)["value"][:, :-2], atol=1e-5, rtol=1e-5)


def test_no_gat_ablation_reads_frames_and_prompt_only(batch: TensorDict) -> None:
    """``model.graph=false``: no graph module, no skip; values ignore the states, not the frames."""
    critic = model("lora", graph=False)
    assert critic.graph is None and "graph" not in trainable_parameters(critic)
    with torch.no_grad():
        reference = critic(batch)["value"]
        states = batch.clone()
        states["obs"] = torch.randn_like(states["obs"])
        torch.testing.assert_close(critic(states)["value"], reference)
        frames = batch.clone()
        frames["frames"] = 255 - frames["frames"]
        assert not torch.allclose(critic(frames)["value"], reference)


def test_graph_is_permutation_invariant_and_ignores_masked_agents() -> None:
    from marl_vlcm.critics.vlcm.model import world_layout

    torch.manual_seed(0)
    graph = GraphEncoder(VlcmModelConfig(**SMALL)).eval()
    obs, actions = torch.randn(2, 3, 4, 10), torch.randn(2, 3, 4, 2)
    adjacency = (torch.rand(2, 3, 4, 4) > 0.5).to(torch.uint8)
    mask = torch.ones(2, 3, 4, dtype=torch.bool)
    mask[:, :, 1] = False  # a hole in the middle (the dense_to_sparse pitfall)
    left = torch.tensor([[400.0, 399.0, 398.0], [20.0, 19.0, 18.0]])
    layouts = [world_layout("offroad-2ag"), world_layout("rware-tiny-2ag")]  # 10 columns: own part only

    def h(obs, actions=actions, adjacency=adjacency, mask=mask, families=("offroad", "rware"), left=left):
        return graph(graph.inputs(obs, actions, adjacency, mask, list(families), layouts, left, [3, 3]))

    reference = h(obs)
    perm = torch.tensor([2, 0, 3, 1])
    torch.testing.assert_close(h(obs[:, :, perm], actions[:, :, perm], adjacency[:, :, perm][:, :, :, perm],
                                 mask[:, :, perm]), reference, atol=1e-5, rtol=1e-5)
    changed = obs.clone()
    changed[:, :, 1] = 100.0
    torch.testing.assert_close(h(changed), reference)
    assert not torch.allclose(h(obs, left=left.flip(0)), reference)
    inputs = graph.inputs(obs, actions, adjacency, mask, ["offroad", "rware"], layouts, left, [3, 3])
    no_edges = dataclasses.replace(inputs, edges=torch.zeros_like(inputs.edges))
    assert inputs.edges.abs().sum() > 0 and not torch.allclose(graph(no_edges), reference)  # edges reach h
    with pytest.raises(ValueError, match="no input encoder for world family"):
        h(obs, families=("vmas", "rware"))
    with pytest.raises(ValueError, match="time_left"):
        h(obs, left=None)


@pytest.mark.parametrize("mode", ["none", "lora"])
def test_adapters_and_heads_save_and_reload(mode: str, batch: TensorDict, tmp_path: Path) -> None:
    critic = model(mode)
    with torch.no_grad():  # move the trainable weights off their init so the reload means something
        for p in critic.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)
        critic.value_shift.fill_(3.0)
        critic.graph.input_scale.fill_(2.0)
    save_critic(tmp_path / "ckpt", critic, {"convention": "causal", "horizon": 6, "gamma": 0.99, "step": 0})
    saved = set(load_trainable_state(tmp_path / "ckpt"))
    assert not any(k.startswith("backbone.") and "lora_" not in k for k in saved)
    assert any("lora_" in k for k in saved) == (mode == "lora") == (tmp_path / "ckpt/adapter").is_dir()
    reloaded, card = load_critic(tmp_path / "ckpt")
    with torch.no_grad():
        torch.testing.assert_close(reloaded.eval()(batch)["value"], critic(batch)["value"])
    assert card["convention"] == "causal"


def test_old_checkpoints_say_mode_and_load_as_adapters(batch: TensorDict, tmp_path: Path) -> None:
    """A card written before ``model.adapters`` (``model.mode``, no ``critic`` entry) is read in today's words:
    ``lora`` -> ``adapters=lora``, ``frozen`` -> ``adapters=none``; new cards say ``adapters`` only."""
    from marl_vlcm.critics.checkpoint import checkpoint_critic

    critic = model("lora")
    save_critic(tmp_path / "ckpt", critic, {"convention": "causal", "horizon": 6, "gamma": 0.99, "step": 0})
    card = json.loads((tmp_path / "ckpt/config.json").read_text())
    assert card["critic"] == "vlcm" and card["model"]["adapters"] == "lora" and "mode" not in card["model"]
    old = {k: v for k, v in card.items() if k != "critic"}
    old["model"] = {**{k: v for k, v in card["model"].items() if k != "adapters"}, "mode": "lora"}
    (tmp_path / "ckpt/config.json").write_text(json.dumps(old))
    assert checkpoint_critic(tmp_path / "ckpt") == "vlcm"
    reloaded = VisionLanguageCritic.from_pretrained(tmp_path / "ckpt")
    assert reloaded.cfg.adapters == "lora" and reloaded.cfg.mode is None
    with torch.no_grad():
        torch.testing.assert_close(reloaded.eval()(batch)["value"], critic(batch)["value"])
    assert model_config({"model": {**old["model"], "mode": "frozen"}}).adapters == "none"
    with pytest.warns(DeprecationWarning, match="model.mode=lora is deprecated: it is model.adapters=lora"):
        assert VlcmModelConfig(mode="lora").adapters == "lora"


def test_checkpoint_of_another_backbone_is_refused(tmp_path: Path, backbone_dir: Path) -> None:
    critic = model()
    save_critic(tmp_path / "ckpt", critic, {"convention": "causal", "horizon": 6, "gamma": 0.99, "step": 0})
    card = json.loads((tmp_path / "ckpt/config.json").read_text())
    card["backbone_fingerprint"]["hidden_size"] = 896
    (tmp_path / "ckpt/config.json").write_text(json.dumps(card))
    with pytest.raises(ValueError, match="was trained on backbone"):
        load_critic(tmp_path / "ckpt")


def test_bf16_backbone_trains_with_fp32_heads(batch: TensorDict) -> None:
    """``model.dtype=bf16`` (the GPU setting): the LM runs in bf16, graph and heads stay fp32, values are
    close to the fp32 model's and gradients reach the graph module and the adapters."""
    reference = model("lora")
    half = model("lora", dtype="bf16")
    assert half.backbone.dtype == torch.bfloat16 and half.value_head.weight.dtype == torch.float32
    half.load_state_dict({k: v.to(half.state_dict()[k].dtype) for k, v in reference.state_dict().items()})
    out = half(batch)
    assert out["value"].dtype == torch.float32
    with torch.no_grad():
        expected = reference(batch)["value"]
    torch.testing.assert_close(out["value"], expected, atol=0.05 * float(expected.abs().max()) + 1e-3, rtol=0)
    out["value"].sum().backward()
    assert half.graph.encoders["offroad"][0].weight.grad.abs().sum() > 0
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for n, p in half.named_parameters() if "lora_B" in n)


def test_reference_architecture_has_the_published_size() -> None:
    """``llava-onevision-0.5b`` built from its config in code (what the GPU benchmark times) has the
    checkpoint's 893.7M parameters and 196 visual tokens per frame."""
    from transformers import LlavaOnevisionForConditionalGeneration

    from marl_vlcm.critics.vlcm.backbones import reference_backbone, reference_config

    config = reference_config("llava-onevision-0.5b")
    with torch.device("meta"):
        vlm = LlavaOnevisionForConditionalGeneration(config)
    count = lambda module: sum(p.numel() for p in module.parameters())  # noqa: E731
    assert round(count(vlm) / 1e6, 1) == 893.7
    assert (round(count(vlm.model.vision_tower) / 1e6, 1) == 397.7
            and round(count(vlm.model.language_model) / 1e6, 1) == 494.1)
    one_layer = reference_backbone("llava-onevision-0.5b", dtype=torch.float32, layers=1)
    assert one_layer.frame_tokens(torch.zeros(2, 3, 384, 384, dtype=torch.uint8)).shape == (2, 196, 896)
    with pytest.raises(ValueError, match="no reference config for backbone 'tiny'; valid: llava-onevision-0.5b"):
        reference_config("tiny")


def test_clip_longer_than_the_context_is_refused(batch: TensorDict) -> None:
    critic = model(max_steps=4)
    with pytest.raises(ValueError, match="longer than max_steps=4"):
        critic(batch)
    critic = model()
    critic.backbone.max_positions = 50
    with pytest.raises(ValueError, match="more than the backbone's context of 50"):
        critic(batch)
    with pytest.raises(ValueError, match="model.adapters='frozen' is invalid; valid: none, lora"):
        VlcmModelConfig(adapters="frozen")
    with pytest.raises(ValueError, match="model.mode='full' is invalid; valid: frozen, lora"):
        VlcmModelConfig(mode="full")


def test_loss_terms_on_hand_made_batches() -> None:
    pred, target = torch.tensor([1.0, 0.0, 2.0]), torch.tensor([1.0, 0.0, -1.0])
    groups = ["a", "a", "b"]
    # only the (0, 1) pair is ordered within a group: softplus(-(1 - 0))
    assert losses.ranking_loss(pred, target, groups).item() == pytest.approx(np.log1p(np.exp(-1.0)))
    assert losses.ranking_loss(pred, target, ["a", "b", "c"]).item() == 0.0
    z = torch.tensor([[1.0, 0.0], [1.0, 0.0], [0.0, 1.0], [1.0, 0.0]])
    positive = torch.tensor([True, True, False, False])
    # positives coincide (0); negative 2 is at cosine distance 1 >= margin (0); negative 3 at 0 -> margin
    assert losses.latent_contrastive_loss(z, positive, ["a"] * 4, margin=0.5).item() == pytest.approx(0.25)
    q = torch.tensor([[0.0, 2.0]])
    assert losses.pinball_loss(q, torch.tensor([1.0]), (0.1, 0.9)).item() == pytest.approx((0.1 + 0.1) / 2)
    lower, upper = torch.zeros(9), torch.ones(9)
    y = torch.tensor([0.5] * 8 + [3.0])  # one point 2 above the upper bound
    assert losses.conformal_margin(lower, upper, y, 0.9) == pytest.approx(2.0)
    assert losses.conformal_margin(lower, upper, y, 0.5) == pytest.approx(-0.5)


TINY_PRETRAIN = ["data.clip.horizon=6", "data.clip.clips_per_episode=4", "data.clip.shuffle_buffer=8", "data.workers=0",
                 "batch_size=4", "micro_batch=2", "model.gat_hidden=32", "model.gat_heads=2", "logger.wandb=false",
                 "warmup_steps=2", "stats_clips=16"]


def pretrain_args(data: Path, run_dir: Path, *extra: str) -> list[str]:
    return ["pretrain", f"data.train=[{data}]", f"run_dir={run_dir}", *TINY_PRETRAIN, *extra]


def trainable_state(run_dir: Path) -> dict[str, torch.Tensor]:
    return load_trainable_state(run_dir / "checkpoint")


def test_pretrain_and_evaluate_with_a_backbone_directory_offline(data: Path, backbone_dir: Path, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """``model.backbone=<dir>``, the path a pretrained LM takes, with the hub offline: a tiny pretrained-style
    backbone saved to a directory pretrains to the same weights as the built-in tiny one (both seed 0), the
    checkpoint names the directory and reloads from it, and ``evaluate-critic`` runs on it."""
    import huggingface_hub

    from marl_vlcm.critics.checkpoint import read_card

    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    from_dir, built = tmp_path / "from-dir", tmp_path / "built"
    cli.main(pretrain_args(data, from_dir, "steps=2", f"model.backbone={backbone_dir}"))
    cli.main(pretrain_args(data, built, "steps=2"))
    a, b = trainable_state(from_dir), trainable_state(built)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], msg=key)
    assert read_card(from_dir / "checkpoint")["model"]["backbone"] == str(backbone_dir)
    cli.main(["evaluate-critic", f"checkpoint={from_dir / 'checkpoint'}", f"splits={{id: [{data}], ood: [{data}]}}",
              "clips=4", "adapt_episodes=[]", "bootstrap_resamples=20", f"run_dir={tmp_path / 'eval'}"])
    evaluation = json.loads((tmp_path / "eval" / "evaluation.json").read_text())
    assert evaluation["backbone"] == str(backbone_dir) and evaluation["splits"]["id"]["worlds"]


def test_pretrain_resumes_exactly_and_ema_moves(data: Path, tmp_path: Path) -> None:
    full, resumed = tmp_path / "full", tmp_path / "resumed"
    cli.main(pretrain_args(data, full, "steps=4", "checkpoint_every=2"))
    cli.main(pretrain_args(data, resumed, "steps=2", "checkpoint_every=2"))
    cli.main(pretrain_args(data, resumed, "steps=4", "checkpoint_every=2", "resume=true"))
    a, b = trainable_state(full), trainable_state(resumed)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=0, rtol=0, msg=key)
    state = torch.load(full / "trainer_state.pt", weights_only=True)
    summary = json.loads((full / "summary.json").read_text())
    assert summary["steps"] == 4
    assert {"loss/value", "loss/rank", "loss/latent", "loss/interval"} <= set(summary["final"])
    assert (full / "losses.png").exists() and (full / "csv").is_dir()
    # EMA: theta_bar = alpha theta_bar + (1 - alpha) theta after every step: between init and the weights
    head = "value_head.weight"
    assert not torch.equal(state["ema"][head], a[head])


def test_pretrain_seed_sets_initialisation_and_clip_stream(data: Path, tmp_path: Path) -> None:
    """``seed`` reaches the trainable parameters and the clip stream; the tiny backbone's weights stay
    fixed and building it leaves the caller's RNG alone (it once reseeded it, so every seed was seed 0)."""
    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    torch.manual_seed(123)
    expected = torch.rand(3)
    torch.manual_seed(123)
    load_backbone("tiny")
    assert torch.equal(torch.rand(3), expected)
    trainers = [VlcmTrainer(OmegaConf.to_object(pretrain_config(data, tmp_path / f"s{seed}", steps=1, seed=seed)))
                for seed in (0, 1)]
    assert [t.cfg.data.clip.seed for t in trainers] == [0, 1]
    a, b = (dict(t.model.named_parameters()) for t in trainers)
    assert not torch.equal(a["value_head.weight"], b["value_head.weight"])
    backbone = [n for n in a if n.startswith("backbone.") and "lora_" not in n]
    assert backbone and all(torch.equal(a[n], b[n]) for n in backbone)
    streams = [next(iter(t.micro_batches(0))) for t in trainers]
    assert not torch.equal(streams[0]["mc_return"], streams[1]["mc_return"])


def test_ema_update_rule(data: Path, tmp_path: Path) -> None:
    """After one step with alpha = 0.25: theta_bar = 0.25 theta_0 + 0.75 theta_1, for trainable tensors only."""
    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    trainer = VlcmTrainer(OmegaConf.to_object(pretrain_config(data, tmp_path / "ema", steps=1, ema=0.25)))
    before = {n: p.detach().clone() for n, p in zip(trainer.names, trainer.params)}
    trainer.train()
    assert set(trainer.ema) == set(trainer.names) and not any(n.startswith("backbone.") and "lora_" not in n
                                                                for n in trainer.ema)
    for name, param in zip(trainer.names, trainer.params):
        torch.testing.assert_close(trainer.ema[name], 0.25 * before[name] + 0.75 * param.detach())


def test_non_finite_loss_stops_with_last_good_checkpoint(data: Path, tmp_path: Path,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    from marl_vlcm.critics.vlcm import trainer as trainer_module

    run_dir = tmp_path / "nan"
    cli.main(pretrain_args(data, run_dir, "steps=2", "checkpoint_every=1"))
    good = trainable_state(run_dir)
    original = trainer_module.VlcmTrainer.loss

    def poisoned(self, batch):
        loss, terms = original(self, batch)
        return loss * float("nan"), terms

    monkeypatch.setattr(trainer_module.VlcmTrainer, "loss", poisoned)
    with pytest.raises(FloatingPointError, match=r"non-finite loss .* last good checkpoint .* \(step 2\)"):
        trainer_module.VlcmTrainer(OmegaConf.to_object(pretrain_config(data, run_dir, steps=4, resume=True))).train()
    for key, value in trainable_state(run_dir).items():
        assert torch.equal(value, good[key])


def pretrain_config(data: Path, run_dir: Path, **overrides):
    from hydra import compose, initialize_config_module

    from marl_vlcm.jobs import pretrain

    pretrain.register_configs()
    args = pretrain_args(data, run_dir, *[f"{k}={str(v).lower() if isinstance(v, bool) else v}"
                                          for k, v in overrides.items()])[1:]
    with initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3"):
        return compose("pretrain", overrides=args)


def free_port() -> int:
    import socket

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def torchrun(*launcher: str, args: list[str]) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", *launcher, "-m", "marl_vlcm.cli", *args]


def assert_same_weights(a_dir: Path, b_dir: Path) -> None:
    a, b = trainable_state(a_dir), trainable_state(b_dir)
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], atol=1e-5, rtol=1e-4, msg=key)


def trainer_of(data: Path, run_dir: Path, **overrides):
    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    return VlcmTrainer(OmegaConf.to_object(pretrain_config(data, run_dir, **overrides)))


DDP_ENV = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(ROOT)}
TWO_STREAMS = ("steps=2", "batch_size=4", "micro_batch=1", "data.streams=2")


@pytest.fixture(scope="module")
def one_process_two_streams(data: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 1-process reference of the DDP tests: the two processes' streams, read in turn by one."""
    one = tmp_path_factory.mktemp("ddp") / "one"
    cli.main(pretrain_args(data, one, *TWO_STREAMS))
    return one


@pytest.mark.e2e
def test_two_process_ddp_equals_one_process_and_reads_half_the_data(data: Path, tmp_path: Path,
                                                                    one_process_two_streams: Path) -> None:
    """DDP on 2 processes takes the steps of 1 process with the same effective batch and streams, each
    rank decoding only its own shards; rank 0 writes the checkpoint; the run resumes on 1 process."""
    two = tmp_path / "two"
    result = subprocess.run(torchrun("--nproc_per_node=2", f"--master_port={free_port()}",
                                     args=pretrain_args(data, two, "steps=2", "batch_size=4", "micro_batch=1")),
                            cwd=ROOT, env=DDP_ENV, capture_output=True, text=True, timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    assert_same_weights(one_process_two_streams, two)
    one_summary = json.loads((one_process_two_streams / "summary.json").read_text())
    two_summary = json.loads((two / "summary.json").read_text())
    assert (two_summary["world_size"], two_summary["streams"]) == (2, 2)
    (total,), per_rank = one_summary["decoded_episodes_per_rank"], two_summary["decoded_episodes_per_rank"]
    assert len(per_rank) == 2 and max(per_rank) < total  # each rank decodes its shards only
    # resume the 2-process run on 1 process (the saved streams carry over) and a copy of the 1-process run alike
    import shutil

    one = shutil.copytree(one_process_two_streams, tmp_path / "one")  # the fixture stays at step 2
    for run_dir in (one, two):
        cli.main(pretrain_args(data, run_dir, "steps=3", "batch_size=4", "micro_batch=1", "resume=true"))
    assert_same_weights(one, two)
    with pytest.raises(ValueError, match="data.streams=1 is invalid on resume"):
        trainer_of(data, two, steps=4, batch_size=4, micro_batch=1, resume=True, **{"data.streams": 1})


@pytest.mark.e2e
def test_two_node_torchrun_equals_one_process(data: Path, tmp_path: Path, one_process_two_streams: Path) -> None:
    """Two ``torchrun`` launchers on this machine, one per node (``--nnodes=2``, a localhost rendezvous)."""
    run_dir, port = tmp_path / "nodes", free_port()
    args = pretrain_args(data, run_dir, "steps=2", "batch_size=4", "micro_batch=1")
    nodes = [subprocess.Popen(torchrun("--nnodes=2", "--nproc_per_node=1", f"--node_rank={rank}", "--rdzv_backend=c10d",
                                       f"--rdzv_endpoint=127.0.0.1:{port}", "--rdzv_id=two-nodes", args=args),
                              cwd=ROOT, env=DDP_ENV, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
             for rank in (0, 1)]
    try:
        outputs = [node.communicate(timeout=300) for node in nodes]
    finally:
        for node in nodes:
            node.kill()
    assert [node.returncode for node in nodes] == [0, 0], outputs[0][1][-2000:] + outputs[1][1][-2000:]
    assert_same_weights(one_process_two_streams, run_dir)
    assert json.loads((run_dir / "summary.json").read_text())["world_size"] == 2


def test_streams_must_fit_the_processes_and_the_data(data: Path, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"data.streams=3 is invalid with 1 process\(es\)"):
        trainer_of(data, tmp_path / "a", steps=1, batch_size=4, micro_batch=1, **{"data.streams": 3})
    with pytest.raises(ValueError, match=r"data.streams=4 is invalid: .* hold 2 shard\(s\)"):
        trainer_of(data, tmp_path / "b", steps=1, batch_size=4, micro_batch=1, **{"data.streams": 4})


@pytest.mark.e2e
def test_critic_grid_trains_evaluates_and_tabulates_variants(data: Path, tmp_path: Path) -> None:
    shared = [*TINY_PRETRAIN, "steps=2"]
    out = tmp_path / "grid"
    cli.main(["critic-grid", f"train=[{data}]", f"calibration=[{data}]", f"+splits={{id: [{data}], ood: [{data}]}}",
              "clips=4", f"run_dir={out}", "pretrain_overrides=[" + ",".join(f"'{a}'" for a in shared) + "]",
              "variants=[{name: frozen, overrides: ['model.adapters=none']}, "
              "{name: no-gat, overrides: ['model.adapters=none', 'model.graph=false']}]"])
    results = json.loads((out / "results.json").read_text())
    assert list(results) == ["frozen", "no-gat"] and results["no-gat"]["steps"] == 2
    card = json.loads((out / "no-gat/checkpoint/config.json").read_text())
    assert card["model"]["graph"] is False
    table = (out / "table.md").read_text()
    assert "| **no-gat** |" in table and "| | Spearman rho |" in table and "ID offroad" in table
    mse = results["no-gat"]["evaluation"]["splits"]["id"]["families"]["offroad"]
    # with its CI
    assert f"| | MSE | {mse['mse']:.3f} [{mse['ci']['mse'][0]:.3f}, {mse['ci']['mse'][1]:.3f}] |" in table
    assert (out / "boxplots.png").stat().st_size > 0


def test_evaluate_critic_writes_table_ii(data: Path, tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    cli.main(pretrain_args(data, run_dir, "steps=2", f"data.calibration=[{data}]"))
    card = json.loads((run_dir / "checkpoint/config.json").read_text())
    assert card["convention"] == "causal" and card["horizon"] == 6
    # node features are standardised with the training clips' statistics: offroad's (family 1) are set,
    # rware's (no rware data) stay the identity
    shift, scale = trainable_state(run_dir)["graph.input_shift"], trainable_state(run_dir)["graph.input_scale"]
    assert (scale[1] >= 0.1).all() and (scale[1] != 1).any() and (shift[1] != 0).any()
    assert torch.equal(scale[0], torch.ones_like(scale[0])) and torch.equal(shift[0], torch.zeros_like(shift[0]))
    old = {**card, "model": {k: v for k, v in card["model"].items() if k not in ("time_left", "input_norm")}}
    assert not model_config(old).input_norm and not model_config(old).time_left  # cards from before both
    out = tmp_path / "eval"
    cli.main(["evaluate-critic", f"checkpoint={run_dir / 'checkpoint'}", f"+splits={{id: [{data}], ood: [{data}]}}",
              "clips=6", "adapt_episodes=[0,1,2]", "adapt_clips_per_episode=3", "bootstrap_resamples=200",
              f"run_dir={out}"])
    results = json.loads((out / "evaluation.json").read_text())
    metrics = results["splits"]["id"]["families"]["offroad"]
    assert set(metrics) >= {"spearman", "mse", "mae", "mpiw", "picp"} and metrics["clips"] == 6
    assert 0.0 <= metrics["picp"] <= 1.0 and metrics["mpiw"] > 0
    # every figure has an episode-bootstrap interval around it; 6 clips over 4 episodes: 1 or 2 each
    assert metrics["episodes"] == 4 and results["bootstrap"]["unit"] == "episode"
    for key in ("spearman", "mse", "mae", "bias", "mpiw", "picp"):
        lo, hi = metrics["ci"][key]
        assert lo <= metrics[key] + 1e-9 and metrics[key] <= hi + 1e-9 or not np.isfinite(metrics[key]), key
    assert metrics["ci"]["mse"][0] < metrics["ci"]["mse"][1]
    table = (out / "table.md").read_text()
    assert "| ID | offroad |" in table and f"{metrics['mse']:.3f} [{metrics['ci']['mse'][0]:.3f}, " in table
    assert (out / "values.png").exists()
    # adaptive coverage: k = 0, 1, 2 recalibrations, all scored on episodes 2 and 3 only
    adaptive = results["splits"]["ood"]["adaptive"][data.name]
    assert [r["k"] for r in adaptive] == [0, 1, 2] and adaptive[0]["margin_shift"] == 0.0
    assert [r["calibration_clips"] for r in adaptive] == [0, 3, 6] and {r["episodes"] for r in adaptive} == {2}
    assert f"| OOD | {data.name} | 2 | 6 |" in table
    rows = (out / "predictions.csv").read_text().splitlines()
    assert rows[0] == "split,world,truth,pred,lower,upper,episode" and len(rows) == 1 + 2 * 6
    id_rows = np.array([[float(x) for x in r.split(",")[2:]] for r in rows[1:] if r.startswith("id,")])
    assert np.isclose(np.mean(id_rows[:, 1] - id_rows[:, 0]), metrics["bias"], atol=1e-4)
    assert sorted(np.bincount(id_rows[:, 4].astype(int)).tolist()) == [1, 1, 2, 2]  # spread over the episodes


def test_value_metrics_on_hand_made_predictions() -> None:
    truth = np.array([0.0, 1.0, 2.0, 3.0])
    m = value_metrics(truth + 1.0, truth, truth + 0.5, truth + 1.5)  # a constant offset outside the intervals
    assert m["spearman"] == pytest.approx(1.0) and m["mse"] == m["mae"] == m["bias"] == pytest.approx(1.0)
    assert m["mpiw"] == pytest.approx(1.0) and m["picp"] == 0.0
    m = value_metrics(truth[::-1].copy(), truth, truth - 1.0, truth + 1.0)
    assert m["spearman"] == pytest.approx(-1.0) and m["bias"] == 0.0 and m["picp"] == 1.0
