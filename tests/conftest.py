"""Fixtures and helpers shared by the test files: the tiny budgets every smoke run uses, tiny datasets collected
once per test process, and the jobs, reference runs and checks that the fault tests of several modules share (a
collection, a finished ``train`` run, a command that must fail, the kill driver, an MA-VLCM checkpoint)."""

from __future__ import annotations

import ast
import hashlib
import json
import os
import re
import shutil
import subprocess
import sys
import tarfile
from collections.abc import Callable
from pathlib import Path

import pytest
import torch

from marl_vlcm import cli
from marl_vlcm.data import ClipConfig, ClipDataset

PACKAGE = Path(__file__).resolve().parents[1] / "marl_vlcm"

# a MAPPO run of two iterations on small networks (add env=, critic= and run_dir=)
TINY_TRAIN = ["total_frames=160", "frames_per_batch=80", "env.num_envs=4", "env.max_steps=10", "logger.wandb=false",
              "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
              "eval.episodes=2"]
# the two ends of the level spectrum, the cheapest collection that still has returns to rank
TWO_LEVELS = "levels=[{name: random, kind: random}, {name: expert}]"
# with ``tiny_dataset()``: a split of two worlds (``<dir>/offroad-2ag``, ``<dir>/offroad-3ag``) instead of one
TINY_SPLIT = ["max_steps=10", "worlds=[{env: offroad-2ag, overrides: {map_size: 24}}, "
              "{env: offroad-3ag, overrides: {map_size: 24}}]"]


@pytest.fixture
def simulated_cpu(monkeypatch: pytest.MonkeyPatch) -> Callable[..., list[float]]:
    """``simulated_cpu(capability, avx512_bf16=False, amx=False, ratio=9.0)``: make torch report that CPU
    capability and bf16 flags and the bf16 matmul probe measure ``ratio``, so that ``precision=auto``'s
    choice is tested on any machine; returns the list of probe results (one entry per probe run)."""
    import torch

    from marl_vlcm import precision

    probes: list[float] = []

    def configure(capability: str, avx512_bf16: bool = False, amx: bool = False, ratio: float = 9.0) -> list[float]:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        monkeypatch.setattr(precision, "_cpu_flags", lambda: (avx512_bf16, amx))
        monkeypatch.setattr(precision, "probe_bf16_ratio", lambda *a, **k: probes.append(ratio) or ratio)
        precision.cpu_bf16_support.cache_clear()
        precision._warn_emulated.cache_clear()
        return probes

    yield configure
    precision.cpu_bf16_support.cache_clear()
    precision._warn_emulated.cache_clear()


@pytest.fixture
def bf16_native_cpu(simulated_cpu) -> None:
    """A CPU with native bf16 (AVX512 with AVX512-BF16, as Zen 4 and Sapphire Rapids), on any machine."""
    simulated_cpu("AVX512", avx512_bf16=True, ratio=0.6)


@pytest.fixture
def tiny_train() -> list[str]:
    """:data:`TINY_TRAIN` (a fresh list: a test may extend it)."""
    return list(TINY_TRAIN)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``tiny_dataset(env="offroad-2ag", *extra)``: a 4-episode collection of ``env`` (10-step episodes, a
    24-cell map for Offroad, random and expert levels, 2 episodes per shard), collected once per distinct
    arguments in this test process. Tests read it; one that changes a dataset copies it first."""
    from marl_vlcm import cli

    made: dict[tuple[str, ...], Path] = {}

    def collect(env: str = "offroad-2ag", *extra: str) -> Path:
        key = (env, *extra)
        if key not in made:
            out = tmp_path_factory.mktemp("tiny-data") / env
            world = ["+overrides.map_size=24"] if env.startswith("offroad") else []
            cli.main(["collect", f"env={env}", f"out_dir={out}", "episodes=4", "+overrides.max_steps=10", *world,
                      "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS, *extra])
            made[key] = out
        return made[key]

    return collect


def package_sources(root: Path = PACKAGE) -> dict[str, tuple[str, bool]]:
    """``{module: (source, is_package)}`` of every module under ``root`` (the import tests read them)."""
    def name(path: Path) -> str:
        parts = path.relative_to(root.parent).with_suffix("").parts
        return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)

    return {name(p): (p.read_text(), p.name == "__init__.py") for p in sorted(root.rglob("*.py"))}


def import_from_base(node: ast.ImportFrom, module: str, is_package: bool) -> str:
    """The absolute module that ``from <base> import ...`` in ``module`` names, relative forms resolved."""
    base = node.module or ""
    if not node.level:
        return base
    anchor = (module if is_package else module.rpartition(".")[0]).split(".")
    anchor = anchor[:len(anchor) - node.level + 1]
    return ".".join(anchor + ([base] if base else []))


# -- the jobs, reference runs and checks of the fault tests (kills, corrupt data, non-finite values, refusals) --
ROOT = Path(__file__).resolve().parents[1]


DRIVER = Path(__file__).with_name("kill_driver.py")


COLLECT = ["collect", "env=offroad-2ag", "episodes=6", "+overrides.max_steps=12", "+overrides.map_size=24",
           "episodes_per_shard=2"]


LEVELS = ["levels=[{name: expert}, {name: random, kind: random}]"]  # the pilot reorders them


TRAIN = ["train", "env=offroad-3ag", "critic=mlp", "total_frames=240", "frames_per_batch=80", "env.num_envs=4",
         "env.max_steps=10", "logger.wandb=false", "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]",
         "critic.hidden=[16]", "eval.episodes=0", "checkpoint_every=1"]


PRETRAIN = ["pretrain", "data.clip.horizon=6", "data.clip.clips_per_episode=2", "data.clip.shuffle_buffer=4",
            "data.workers=0", "batch_size=2", "micro_batch=2", "model.gat_hidden=16", "model.gat_heads=1",
            "logger.wandb=false", "warmup_steps=1", "stats_clips=8", "steps=3", "checkpoint_every=1"]


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def tree(directory: Path) -> dict[str, str]:
    """sha256 of every file under ``directory`` (what a rejected command must leave as it was)."""
    return {str(p.relative_to(directory)): digest(p) for p in sorted(directory.rglob("*")) if p.is_file()}


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def flip(path: Path, suffix: str, sample: int = 1, count: int = 8) -> str:
    """Flip ``count`` bytes in the middle of the ``suffix`` member of the ``sample``-th sample; its key."""
    with tarfile.open(path) as tar:
        member = [m for m in tar.getmembers() if m.name.endswith(suffix)][sample]
    data = bytearray(path.read_bytes())
    middle = member.offset_data + member.size // 2
    for i in range(middle, middle + count):
        data[i] ^= 0xFF
    path.write_bytes(bytes(data))
    return member.name.split(".")[0]


def driver(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, str(DRIVER), *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def fails(args: list[str], capsys: pytest.CaptureFixture, pattern: str) -> None:
    """``marl-vlcm <args>`` exits non-zero (Hydra prints the error) with an error matching ``pattern``."""
    capsys.readouterr()
    with pytest.raises(SystemExit) as info:
        cli.main(args)
    assert info.value.code != 0
    err = capsys.readouterr().err
    assert re.search(pattern, err, re.S), err[-3000:]


def collect_dataset(out: Path, *extra: str) -> Path:
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS, *extra])
    return out


@pytest.fixture(scope="session")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference collection (uninterrupted), levels reordered by the pilot."""
    return collect_dataset(tmp_path_factory.mktemp("faults") / "data")


@pytest.fixture(scope="session")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished one-iteration ``train`` run (tests copy it before changing it)."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    cli.main([*TRAIN, f"run_dir={run_dir}", "total_frames=80"])
    return run_dir


@pytest.fixture(scope="session")
def train_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("train") / "reference"
    cli.main([*TRAIN, f"run_dir={run_dir}"])
    return run_dir


@pytest.fixture(scope="session")
def pretrain_reference(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("pretrain") / "reference"
    cli.main([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"])
    return run_dir


def shard_digests(directory: Path) -> dict[str, str]:
    return {p.name: digest(p) for p in sorted(directory.glob("shard-*.tar"))}


def learner(run_dir: Path) -> dict[str, torch.Tensor]:
    return torch.load(run_dir / "checkpoint.pt", weights_only=True)["learner"]


def critic_tensors(run_dir: Path) -> dict[str, torch.Tensor]:
    from safetensors.torch import load_file

    return load_file(str(run_dir / "checkpoint" / "critic.safetensors"))


def assert_equal_tensors(a: dict[str, torch.Tensor], b: dict[str, torch.Tensor]) -> None:
    assert a.keys() == b.keys()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)


def in_process(job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False,
                    **_: object) -> None:
    """``grid.run_job`` without a subprocess (the same CLI, minus an interpreter start per run)."""
    cli.main([job, *args])


VLCM_CARD = {"convention": "causal", "horizon": 4, "gamma": 0.99, "actions": "previous", "step": 0}


def tiny_vlcm(directory: Path, card: dict | None = VLCM_CARD, backbone: str = "tiny") -> Path:
    """An (untrained) tiny MA-VLCM checkpoint, written as ``marl-vlcm pretrain`` writes one (``card=None``:
    a bare ``save_pretrained`` folder)."""
    from marl_vlcm.critics.vlcm.config import VlcmModelConfig
    from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, save_critic

    model = VisionLanguageCritic(VlcmModelConfig(backbone=backbone, gat_hidden=16, gat_heads=1))
    if card is None:
        model.save_pretrained(directory)
        return directory
    return save_critic(directory, model, card)


CUSTOM_CODE = '''from pathlib import Path
Path({marker!r}).write_text("custom code ran")
from transformers import PretrainedConfig, PreTrainedTokenizerFast


class CustomConfig(PretrainedConfig):
    model_type = "custom-vlm"


class CustomTokenizer(PreTrainedTokenizerFast):
    """Never imported by marl-vlcm: loading refuses a folder's own code."""
'''


def backbone_with_code(directory: Path, where: str) -> tuple[Path, Path]:
    """A saved tiny backbone whose config (``where="config"``) or tokenizer config maps to a Python file of its
    own (``auto_map``) that writes a marker file when imported; ``(folder, marker)``."""
    marker = directory / "CUSTOM_CODE_RAN"
    (directory / "custom.py").write_text(CUSTOM_CODE.format(marker=str(marker)))
    name = {"config": "config.json", "tokenizer": "tokenizer_config.json"}[where]
    config = json.loads((directory / name).read_text())
    if where == "config":
        config.update(model_type="custom-vlm", auto_map={"AutoConfig": "custom.CustomConfig"})
    else:
        config.update(tokenizer_class="CustomTokenizer", auto_map={"AutoTokenizer": [None, "custom.CustomTokenizer"]})
    (directory / name).write_text(json.dumps(config))
    return directory, marker


@pytest.fixture
def critic_on_a_backbone_with_code(tmp_path: Path, request: pytest.FixtureRequest) -> tuple[Path, Path]:
    """``(critic checkpoint, marker)``: an MA-VLCM whose ``model.backbone`` is a local folder that then gets
    code of its own (in its config or its tokenizer config, ``request.param``)."""
    from marl_vlcm.critics.vlcm.backbones import save_tiny

    backbone = save_tiny(tmp_path / "backbone")
    checkpoint = tiny_vlcm(tmp_path / "checkpoint", backbone=str(backbone))
    return checkpoint, backbone_with_code(backbone, request.param)[1]


def clips(directory: Path | str, on_error: str = "raise") -> tuple[list, ClipDataset]:
    dataset = ClipDataset(str(directory), ClipConfig(horizon=4, clips_per_episode=1, shuffle_buffer=0,
                                                     on_error=on_error))
    return list(dataset), dataset


def tiny_mlp(directory: Path) -> Path:
    """A ``pretrain-mlp`` checkpoint (untrained weights) for ``critic=mlp critic.checkpoint=``."""
    from marl_vlcm.critics.mlp.config import MlpCriticConfig
    from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained

    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    return save_pretrained(directory, ObservationValueNet(cfg), cfg, {"steps": 0})


@pytest.fixture(scope="session")
def vlcm_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_vlcm(tmp_path_factory.mktemp("vlcm") / "checkpoint")


@pytest.fixture(scope="session")
def mlp_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_mlp(tmp_path_factory.mktemp("mlp") / "checkpoint")
