"""The MA-VLCM shared as the Hub shares models: save_pretrained / from_pretrained (a folder, a mocked hub
cache, offline), the peft adapter folder, the tokenizer saved once, the model card, push_to_hub (mocked),
and old-format checkpoints (refused with the conversion command, then converted)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import huggingface_hub
import pytest
import torch
from tensordict import TensorDict

from marl_vlcm import cli
from marl_vlcm.critics import checkpoint as ckpt
from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, VlcmModelConfig
from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips

SMALL = {"gat_hidden": 32, "gat_heads": 2}
CARD = {"convention": "causal", "horizon": 6, "gamma": 0.99, "actions": "previous", "step": 7, "target": "mc",
        "worlds": ["offroad-2ag"], "data": {"train": ["data/id-train"], "calibration": []}, "recipe": {"lr": 1e-3}}
COMMIT = "0123456789abcdef0123456789abcdef01234567"


@pytest.fixture(scope="module")
def batch(tmp_path_factory: pytest.TempPathFactory) -> TensorDict:
    out = tmp_path_factory.mktemp("hub-data") / "offroad"
    cli.main(["collect", "env=offroad-2ag", f"out_dir={out}", "episodes=2", "+overrides.max_steps=8",
              "+overrides.map_size=24", "pilot_episodes=0", "levels=[{name: random, kind: random}, {name: expert}]"])
    clips = list(ClipDataset(str(out),
                             ClipConfig(horizon=6, convention="causal", clips_per_episode=2, shuffle_buffer=0)))
    return collate_clips(clips[:3])


def trained(adapters: str) -> VisionLanguageCritic:
    torch.manual_seed(0)
    model = VisionLanguageCritic(VlcmModelConfig(adapters=adapters, **SMALL)).eval()
    with torch.no_grad():  # off their init (LoRA's B starts at zero), so that a reload means something
        for p in model.parameters():
            if p.requires_grad:
                p.add_(torch.randn_like(p) * 0.05)
        model.value_shift.fill_(2.0)
    model.card = dict(CARD)
    return model


def values(model: VisionLanguageCritic, batch: TensorDict) -> torch.Tensor:
    with torch.no_grad():
        return model.eval()(batch.clone())["value"]


@pytest.fixture(scope="module")
def lora_dir(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, VisionLanguageCritic]:
    model = trained("lora")
    directory = tmp_path_factory.mktemp("hub") / "ma-vlcm-tiny"
    model.save_pretrained(directory)
    return directory, model


def test_folder_round_trip_gives_identical_outputs(lora_dir, batch: TensorDict) -> None:
    directory, model = lora_dir
    names = {p.relative_to(directory).as_posix() for p in directory.rglob("*") if p.is_file()}
    assert names == {"config.json", "model.safetensors", "adapter/adapter_config.json",
                     "adapter/adapter_model.safetensors", "tokenizer.json", "README.md"}
    reloaded = VisionLanguageCritic.from_pretrained(directory)
    assert torch.equal(values(reloaded, batch), values(model, batch))
    assert reloaded.card["step"] == 7 and reloaded.cfg == model.cfg
    config = json.loads((directory / "config.json").read_text())
    assert config["model"]["backbone"] == "tiny" and "backbone_revision" in config["model"]
    assert config["backbone_fingerprint"]["tokenizer_sha256"] == ckpt.tokenizer_fingerprint(model.backbone.tokenizer)


def test_frozen_model_has_no_adapter_folder(batch: TensorDict, tmp_path: Path) -> None:
    model = trained("none")
    model.save_pretrained(tmp_path / "frozen")
    assert not (tmp_path / "frozen/adapter").exists()
    assert torch.equal(values(VisionLanguageCritic.from_pretrained(tmp_path / "frozen"), batch), values(model, batch))


def test_adapter_folder_loads_with_peft_alone(lora_dir) -> None:
    from peft import PeftModel

    from marl_vlcm.critics.vlcm.backbones import load_backbone

    directory, model = lora_dir
    base = load_backbone("tiny").model
    peft_model = PeftModel.from_pretrained(base, str(directory / "adapter"))
    loaded = {k.replace("base_model.model.", "backbone.model.", 1): v for k, v in peft_model.state_dict().items()
              if "lora_" in k}
    ours = {k: v for k, v in model.state_dict().items() if "lora_" in k}
    assert loaded.keys() == ours.keys() and all(torch.equal(loaded[k], ours[k]) for k in ours)


def test_tokenizer_is_loaded_from_the_checkpoint_not_rebuilt(lora_dir, monkeypatch: pytest.MonkeyPatch) -> None:
    from marl_vlcm.critics.vlcm import backbones

    directory, _ = lora_dir

    def refuse():
        raise AssertionError("the tiny tokenizer was rebuilt")

    monkeypatch.setattr(backbones, "tiny_tokenizer", refuse)
    VisionLanguageCritic.from_pretrained(directory)
    tampered = directory.parent / "tampered"
    shutil.copytree(directory, tampered)
    text = json.loads((tampered / "tokenizer.json").read_text())
    text["model"]["vocab"]["zzz-new-token"] = len(text["model"]["vocab"])
    (tampered / "tokenizer.json").write_text(json.dumps(text))
    with pytest.raises(ValueError, match="does not match the fingerprint"):
        VisionLanguageCritic.from_pretrained(tampered)


def test_model_card_names_backbone_data_recipe_and_table(lora_dir, tmp_path: Path) -> None:
    directory, _ = lora_dir
    card = (directory / "README.md").read_text()
    assert card.startswith("---\nlibrary_name: marl-vlcm")
    for text in ("backbone: `tiny`", "LoRA r=16", "worlds: offroad-2ag", "datasets: data/id-train", "- lr: 0.001"):
        assert text in card, text
    copy = tmp_path / "card"
    shutil.copytree(directory, copy)
    ckpt.write_model_card(copy, ckpt.read_card(copy), evaluation="| split | world | Spearman |\n| ID | offroad | 0.9 |")
    ckpt.write_model_card(copy, ckpt.read_card(copy))  # a rewrite keeps the table
    assert "## Evaluation\n\n| split | world | Spearman |" in (copy / "README.md").read_text()


def test_hub_id_from_a_mocked_offline_cache(lora_dir, batch: TensorDict, tmp_path: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """The hub cache layout (``models--<owner>--<name>/snapshots/<commit>``, ``refs/main``), offline: a hub id
    and a revision resolve to the snapshot; nothing is downloaded (``HF_HUB_OFFLINE``)."""
    directory, model = lora_dir
    cache = tmp_path / "hub"
    repo = cache / "models--someone--ma-vlcm-tiny"
    shutil.copytree(directory, repo / "snapshots" / COMMIT)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text(COMMIT)
    monkeypatch.setenv("HF_HUB_CACHE", str(cache))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_CACHE", str(cache))
    monkeypatch.setattr(huggingface_hub.constants, "HF_HUB_OFFLINE", True)
    expected = values(model, batch)
    for revision in (None, "main", COMMIT):
        reloaded = VisionLanguageCritic.from_pretrained("someone/ma-vlcm-tiny", revision=revision)
        assert torch.equal(values(reloaded, batch), expected), revision
    with pytest.raises(Exception, match="(?i)offline|cannot find|not found|LocalEntryNotFound"):
        VisionLanguageCritic.from_pretrained("someone/not-cached")


def test_push_to_hub_uploads_the_saved_folder(monkeypatch: pytest.MonkeyPatch) -> None:
    uploaded = {}

    class Repo:
        repo_id = "someone/ma-vlcm-tiny"

    def upload_folder(self, *, repo_id, folder_path, **kwargs):
        uploaded["repo_id"] = repo_id
        uploaded["files"] = sorted(p.relative_to(folder_path).as_posix()
                                   for p in Path(folder_path).rglob("*") if p.is_file())
        return "commit-url"

    monkeypatch.setattr(huggingface_hub.HfApi, "create_repo", lambda self, **kwargs: Repo())
    monkeypatch.setattr(huggingface_hub.HfApi, "upload_folder", upload_folder)
    assert trained("lora").push_to_hub("someone/ma-vlcm-tiny") == "commit-url"
    assert uploaded["repo_id"] == "someone/ma-vlcm-tiny"
    expected = {"config.json", "model.safetensors", "adapter/adapter_model.safetensors", "README.md"}
    assert expected <= set(uploaded["files"])


@pytest.mark.faults
@pytest.mark.parametrize("critic_on_a_backbone_with_code", ["config", "tokenizer"], indirect=True)
def test_loading_a_critic_runs_no_code_of_its_backbone(critic_on_a_backbone_with_code: tuple[Path, Path]) -> None:
    from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, load_critic

    checkpoint, marker = critic_on_a_backbone_with_code
    for load in (load_critic, VisionLanguageCritic.from_pretrained):
        with pytest.raises(ValueError, match=r"needs its own Python code to load .*marl-vlcm never runs code from a "
                                             r"model \(trust_remote_code=False\)"):
            load(checkpoint)
    assert not marker.exists()
