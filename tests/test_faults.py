"""Fault injection: kills, corrupt data, non-finite values, full disks, stale temp files and rejected
commands. Each fault must be recovered (a resumed run equals an uninterrupted one) or reported naming
what is bad (the shard and the sample, the iteration, the path); nothing bad is ever written as good.

The default suite runs one case of each kind; ``-m slow`` runs the full matrix (SIGKILL of ``train``,
``pretrain`` and ``collect`` at many points, every corruption against loader and ``check-data``).
``benchmarks/bench_faults.py`` runs both and records how many cases held.
"""

from __future__ import annotations

import errno
import hashlib
import io
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import tarfile
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.data import ClipConfig, ClipDataset, DataError
from marl_vlcm.jobs import collect
from marl_vlcm.jobs.check_data import check_dataset

from conftest import fails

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


# -- helpers -----------------------------------------------------------------------------------------
def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def copy_dataset(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def members(path: Path) -> list[tuple[tarfile.TarInfo, bytes]]:
    with tarfile.open(path) as tar:
        return [(m, tar.extractfile(m).read()) for m in tar.getmembers()]


def rewrite_tar(path: Path, items: list[tuple[tarfile.TarInfo, bytes]]) -> None:
    with tarfile.open(path, "w", format=tarfile.PAX_FORMAT) as tar:
        for info, data in items:
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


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


def relabel(path: Path, sample: int = 1) -> str:
    """Rewrite the ``sample``-th sample's ``meta.json`` with another (valid) level; its key."""
    items = members(path)
    metas = [i for i, (m, _) in enumerate(items) if m.name.endswith("meta.json")]
    info, data = items[metas[sample]]
    meta = json.loads(data)
    meta["level"], meta["level_name"] = 1 - meta["level"], "expert" if meta["level_name"] == "random" else "random"
    items[metas[sample]] = (info, json.dumps(meta, sort_keys=True).encode())
    rewrite_tar(path, items)
    return info.name.split(".")[0]


def edit_manifest(directory: Path, **shard0) -> None:
    manifest = json.loads((directory / "manifest.json").read_text())
    manifest["shards"][0].update(shard0)
    (directory / "manifest.json").write_text(json.dumps(manifest))


def clips(directory: Path | str, on_error: str = "raise") -> tuple[list, ClipDataset]:
    dataset = ClipDataset(str(directory), ClipConfig(horizon=4, clips_per_episode=1, shuffle_buffer=0,
                                                     on_error=on_error))
    return list(dataset), dataset


def driver(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.run([sys.executable, str(DRIVER), *args], env=env, capture_output=True, text=True,
                          timeout=timeout)


def collect_dataset(out: Path, *extra: str) -> Path:
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS, *extra])
    return out


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The reference collection (uninterrupted), levels reordered by the pilot."""
    return collect_dataset(tmp_path_factory.mktemp("faults") / "data")


@pytest.fixture(scope="module")
def trained(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A finished one-iteration ``train`` run (tests copy it before changing it)."""
    run_dir = tmp_path_factory.mktemp("trained") / "run"
    cli.main([*TRAIN, f"run_dir={run_dir}", "total_frames=80"])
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


# -- 1. a restarted collection keeps its level labels -------------------------------------------------
def test_restart_with_another_pilot_keeps_level_labels(dataset: Path, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "restarted"
    original, calls = collect.WorldCollector.shard, {"n": 0}

    def killed_after_two(self, index, bar):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return original(self, index, bar)

    monkeypatch.setattr(collect.WorldCollector, "shard", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        collect_dataset(out)
    monkeypatch.setattr(collect.WorldCollector, "shard", original)
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=0", *LEVELS])  # restarted without the pilot
    assert shard_digests(out) == shard_digests(dataset)
    manifest, reference = (json.loads((d / "manifest.json").read_text()) for d in (out, dataset))
    assert manifest["levels"] == [{**lv, **{k: manifest["levels"][i][k] for k in ("episodes_per_s", "steps_per_s")}}
                                  for i, lv in enumerate(reference["levels"])]
    check_dataset(out)


# -- 2. a corrupt frame is skipped or named -----------------------------------------------------------
def test_corrupt_frame_is_named_and_skipped(dataset: Path, tmp_path: Path) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    key = flip(bad / "shard-00001.tar", "frames.pngs")
    for source in (bad, bad / "shard-00001.tar"):  # with its manifest, and as a bare shard
        with pytest.raises(DataError, match=rf"shard-00001\.tar.*{key}"):
            clips(source)
        good, loader = clips(source, on_error="skip")
        assert sum(loader.skipped.values()) == 1 and len(good) == (5 if source == bad else 1)
    with pytest.raises(SystemExit, match=rf"shard-00001\.tar.*{key}"):
        cli.main(["check-data", str(bad)])


def test_pretrain_skips_a_corrupt_frame(dataset: Path, tmp_path: Path) -> None:
    """The issue's reproduction: 8 flipped bytes in a frame, ``pretrain ... data.clip.on_error=skip``."""
    bad = copy_dataset(dataset, tmp_path / "bad")
    flip(bad / "shard-00000.tar", "frames.pngs", sample=0)
    run_dir = tmp_path / "run"
    cli.main([*PRETRAIN, f"data.train=[{bad}]", f"data.calibration=[{bad}]", "data.clip.on_error=skip",
              f"run_dir={run_dir}", "steps=2", "checkpoint_every=2"])
    history = json.loads((run_dir / "summary.json").read_text())["history"]
    assert max(h["data/skipped_samples"] for h in history) == 1


# -- 3. MAPPO stops on non-finite values; evaluate-policy refuses them --------------------------------
def test_mappo_divergence_stops_before_a_bad_checkpoint(trained: Path, tmp_path: Path,
                                                        capsys: pytest.CaptureFixture) -> None:
    """The issue's ``actor.lr=critic.lr=1e30``: stopped at the iteration that diverged, naming it and the
    quantities; no non-finite checkpoint is written, and ``evaluate-policy`` refuses one."""
    from marl_vlcm.checkpoint import non_finite_tensors

    run_dir = tmp_path / "diverged"
    fails([*TRAIN, f"run_dir={run_dir}", "actor.lr=1e30", "critic.lr=1e30"], capsys,
          r"FloatingPointError: non-finite values at iteration 1: loss loss_objective=nan.*"
          r"non-finite learner tensor.*no checkpoint was written")
    assert not (run_dir / "checkpoint.pt").exists() and not (run_dir / "summary.json").exists()
    state = torch.load(trained / "checkpoint.pt", weights_only=True)
    assert not non_finite_tensors(state["learner"])
    state["learner"][next(k for k in state["learner"] if k.startswith("actor."))].fill_(float("nan"))
    torch.save(state, tmp_path / "poisoned.pt")
    fails(["evaluate-policy", f"checkpoint={tmp_path / 'poisoned.pt'}", "episodes=1", f"run_dir={tmp_path / 'eval'}",
           "video=false"], capsys, r"poisoned\.pt holds 1 non-finite tensor")


# -- 4. a rejected command leaves the run's config.yaml alone ------------------------------------------
def test_rejected_command_keeps_the_runs_config(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = Path(shutil.copytree(trained, tmp_path / "finished"))
    before = (run_dir / "config.yaml").read_text()
    fails([*TRAIN, f"run_dir={run_dir}", "total_frames=-5"], capsys, "total_frames=-5 is invalid")
    assert (run_dir / "config.yaml").read_text() == before
    # 7. resume compares the saved config; resume without a checkpoint says so
    fails([*TRAIN, f"run_dir={run_dir}", "resume=true", "seed=1"], capsys,
          r"1 field\(s\) that must match: seed: 0 -> 1")
    fails([*TRAIN, f"run_dir={run_dir}", "resume=true", "env=offroad-5ag", "env.num_envs=4", "env.max_steps=10"],
          capsys, r"env.name: 'offroad-3ag' -> 'offroad-5ag'")
    assert (run_dir / "config.yaml").read_text() == before
    cli.main([*TRAIN, f"run_dir={run_dir}", "resume=true", "total_frames=160"])  # a longer run may resume
    assert json.loads((run_dir / "summary.json").read_text())["frames"] == 160
    fails([*TRAIN, f"run_dir={tmp_path / 'empty'}", "resume=true"], capsys,
          r"resume=true but .*empty.checkpoint\.pt does not exist")


# -- 5. pretraining never saves a blown-up state -------------------------------------------------------
def test_pretrain_divergence_keeps_a_good_checkpoint(dataset: Path, tmp_path: Path,
                                                     capsys: pytest.CaptureFixture) -> None:
    from marl_vlcm.critics.vlcm.trainer import VlcmTrainer

    run_dir = tmp_path / "diverged"
    fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}", "lr=1e30", "warmup_steps=0", "steps=4"],
          capsys, "FloatingPointError: non-finite")
    if (run_dir / "trainer_state.pt").exists():  # whatever was saved is finite and trains on finitely
        args = [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}", "lr=1e30", "warmup_steps=0", "steps=4",
                "resume=true"]
        from hydra import compose, initialize_config_dir

        from marl_vlcm.jobs import pretrain

        pretrain.register_configs()
        with initialize_config_dir(config_dir=str(cli.PRESETS), version_base="1.3"):
            cfg = OmegaConf.to_object(compose("pretrain", overrides=args[1:]))
        trainer = VlcmTrainer(cfg)
        params = torch.cat([p.detach().flatten() for p in trainer.params])
        assert torch.isfinite(params).all()
        loss, _ = trainer.loss(next(trainer.micro_batches(trainer.step)))
        assert torch.isfinite(loss)


# -- 6. the loader verifies the manifest, naming shard and sample ---------------------------------------
@pytest.mark.parametrize("fault", ["meta", "arrays", "checksum", "count"])
def test_loader_verifies_the_manifest(dataset: Path, tmp_path: Path, fault: str) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    shard = bad / "shard-00000.tar"
    key = {"meta": lambda: relabel(shard), "arrays": lambda: flip(shard, "arrays.npz"),
           "checksum": lambda: edit_manifest(bad, sha256="0" * 64),
           "count": lambda: edit_manifest(bad, samples=1)}[fault]()
    pattern = {"meta": rf"shard-00000\.tar.*{key}.*digest", "arrays": rf"shard-00000\.tar.*{key}",
               "checksum": r"shard-00000\.tar.*checksum was edited",
               "count": r"shard-00000\.tar: 2 samples, the manifest lists 1"}
    with pytest.raises(DataError, match=pattern[fault]):
        clips(bad)
    with pytest.raises(SystemExit, match=pattern[fault]):
        cli.main(["check-data", str(bad)])
    good, loader = clips(bad, on_error="skip")
    lost = {"meta": 1, "arrays": 1, "checksum": 2, "count": 0}[fault]
    assert sum(loader.skipped.values()) == lost and len(good) == 6 - lost
    assert all(c["level"] == int(c["key"].split("-L")[1][:2]) for c in good)  # nothing mislabelled is used


# -- 8. clear messages -----------------------------------------------------------------------------------
def test_clear_messages_for_device_backbone_and_full_disk(dataset: Path, tmp_path: Path, capsys: pytest.CaptureFixture,
                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    if not torch.cuda.is_available():
        fails([*TRAIN, f"run_dir={tmp_path / 'cuda'}", "device=cuda"], capsys,
              "device='cuda' is invalid: CUDA is not available.*usable here: cpu")
        fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={tmp_path / 'cuda'}", "device=cuda"], capsys,
              "device='cuda' is invalid")
    missing = tmp_path / "no" / "such" / "backbone"
    fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={tmp_path / 'bb'}", f"model.backbone={missing}"], capsys,
          f"model.backbone='{missing}' is invalid: no directory")
    simulate_full_disk(monkeypatch)
    from marl_vlcm.checkpoint import save_checkpoint

    target = tmp_path / "full" / "checkpoint.pt"
    with pytest.raises(OSError, match=f"no space left on device while writing {target}") as info:
        save_checkpoint(target, {"weights": torch.zeros(10_000)})
    assert info.value.errno == errno.ENOSPC and list(target.parent.iterdir()) == []


def simulate_full_disk(monkeypatch: pytest.MonkeyPatch, limit: int = 1024) -> None:
    """Writes to temp files (``.<name>.tmp<pid>``) fail with ENOSPC after ``limit`` bytes."""
    import builtins

    real_open = builtins.open

    class Full(io.RawIOBase):
        def __init__(self, handle):
            self.handle, self.written = handle, 0

        def writable(self):
            return True

        def write(self, data):
            self.written += len(data)
            if self.written > limit:
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return self.handle.write(data)

        def fileno(self):
            return self.handle.fileno()

        def close(self):
            self.handle.close()
            super().close()

    def fake_open(file, mode="r", *args, **kwargs):
        handle = real_open(file, mode, *args, **kwargs)
        if ".tmp" in Path(str(file)).name and ("w" in mode or "a" in mode) and "b" in mode:
            return Full(handle)
        return handle

    monkeypatch.setattr(builtins, "open", fake_open)


# -- 9. stale temp files are removed on restart -----------------------------------------------------------
def test_restart_removes_stale_temp_files(dataset: Path, trained: Path, tmp_path: Path) -> None:
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True,
                          text=True).stdout.strip()  # a pid that is gone
    out = copy_dataset(dataset, tmp_path / "data")
    stale = [out / f".shard-00003.tar.tmp{dead}.tar", out / f".shard-00001.json.tmp{dead}.json"]
    run_dir = Path(shutil.copytree(trained, tmp_path / "run"))
    stale += [run_dir / f".checkpoint.pt.tmp{dead}.pt"]
    live = run_dir / f".checkpoint.pt.tmp{os.getppid()}.pt"  # a writer still running: left alone
    for path in [*stale, live]:
        path.write_bytes(b"half a file")
    cli.main([*COLLECT, f"out_dir={out}", "pilot_episodes=0", *LEVELS])
    cli.main([*TRAIN, f"run_dir={run_dir}", "total_frames=160", "resume=true"])
    assert [p for p in stale if p.exists()] == [] and live.exists()


# -- kills (SIGKILL at a write) ----------------------------------------------------------------------------
def test_collect_killed_during_a_shard_write_resumes_to_identical_shards(dataset: Path, tmp_path: Path) -> None:
    out = tmp_path / "killed"
    job = [*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS]
    first = driver("mid", "4", *job)  # writes: config.yaml, collect.json, sidecar 0, shard 0 (killed)
    assert first.returncode == -signal.SIGKILL
    assert any(p.name.startswith(".shard-00000.tar.tmp") for p in out.iterdir())
    final = driver("none", "0", *job)
    assert final.returncode == 0, final.stderr[-2000:]
    assert shard_digests(out) == shard_digests(dataset)
    assert not [p for p in out.iterdir() if ".tmp" in p.name]


COLLECT_WRITES = 3 + 2 * 3 + 1  # config.yaml, collect.json, (sidecar, shard) x 3, manifest (+ plot)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", range(2, COLLECT_WRITES))
def test_collect_killed_anywhere_resumes_to_identical_shards(dataset: Path, tmp_path: Path, mode: str,
                                                              n: int) -> None:
    out = tmp_path / "killed"
    job = [*COLLECT, f"out_dir={out}", "pilot_episodes=2", *LEVELS]
    driver(mode, str(n), *job)
    if (out / "collect.json").exists():  # the level order is saved: a restart may use any pilot setting
        job = [a if a != "pilot_episodes=2" else f"pilot_episodes={n % 3}" for a in job]
    final = driver("none", "0", *job)
    assert final.returncode == 0, final.stderr[-2000:]
    assert shard_digests(out) == shard_digests(dataset)
    check_dataset(out, decode_frames=True)


@pytest.fixture(scope="module")
def train_reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("train") / "reference"
    cli.main([*TRAIN, f"run_dir={run_dir}"])
    return run_dir


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", [2, 3, 4])  # config.yaml, then checkpoint.pt after iterations 1, 2, 3
def test_train_killed_at_a_checkpoint_write_resumes_to_equal_parameters(train_reference: Path, tmp_path: Path,
                                                                         mode: str, n: int) -> None:
    run_dir = tmp_path / "killed"
    driver(mode, str(n), *TRAIN, f"run_dir={run_dir}")
    resume = f"resume={str((run_dir / 'checkpoint.pt').exists()).lower()}"
    final = driver("none", "0", *TRAIN, f"run_dir={run_dir}", resume)
    assert final.returncode == 0, final.stderr[-2000:]
    assert_equal_tensors(learner(run_dir), learner(train_reference))


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(2))
@pytest.mark.parametrize("job", ["train", "pretrain", "collect"])
def test_killed_at_a_random_time_resumes_to_equal_results(dataset: Path, train_reference: Path,
                                                          pretrain_reference: Path, tmp_path: Path, job: str,
                                                          seed: int) -> None:
    run_dir = tmp_path / "killed"
    args = {"train": [*TRAIN, f"run_dir={run_dir}"],
            "pretrain": [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"],
            "collect": [*COLLECT, f"out_dir={run_dir}", "pilot_episodes=2", *LEVELS]}[job]
    kill_at_random_time([sys.executable, "-m", "marl_vlcm.cli", *args], seed=zlib.crc32(f"{job}/{seed}".encode()),
                        low=3.0, high=12.0)
    state = {"train": "checkpoint.pt", "pretrain": "trainer_state.pt", "collect": None}[job]
    resume = [f"resume={str((run_dir / state).exists()).lower()}"] if state else []
    final = driver("none", "0", *args, *resume)
    assert final.returncode == 0, final.stderr[-2000:]
    if job == "train":
        assert_equal_tensors(learner(run_dir), learner(train_reference))
    elif job == "pretrain":
        assert_equal_tensors(critic_tensors(run_dir), critic_tensors(pretrain_reference))
    else:
        assert shard_digests(run_dir) == shard_digests(dataset)


def kill_at_random_time(command: list[str], seed: int, low: float, high: float) -> None:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    process = subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    time.sleep(random.Random(seed).uniform(low, high))
    process.send_signal(signal.SIGKILL)
    process.wait()


@pytest.fixture(scope="module")
def pretrain_reference(dataset: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    run_dir = tmp_path_factory.mktemp("pretrain") / "reference"
    cli.main([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"])
    return run_dir


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["mid", "after"])
@pytest.mark.parametrize("n", [2, 3, 4, 5])  # config.yaml, then (trainer_state, critic) per step
def test_pretrain_killed_at_a_checkpoint_write_resumes_to_equal_parameters(dataset: Path, pretrain_reference: Path,
                                                                            tmp_path: Path, mode: str, n: int) -> None:
    run_dir = tmp_path / "killed"
    job = [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"]
    driver(mode, str(n), *job)
    final = driver("none", "0", *job, f"resume={str((run_dir / 'trainer_state.pt').exists()).lower()}")
    assert final.returncode == 0, final.stderr[-2000:]
    assert_equal_tensors(critic_tensors(run_dir), critic_tensors(pretrain_reference))
    assert not [p for p in run_dir.iterdir() if ".tmp" in p.name or ".old" in p.name]


# -- the corruption matrix ---------------------------------------------------------------------------------
CORRUPTIONS = ["truncate", "flip-frames", "flip-arrays", "flip-meta", "relabel-meta", "delete", "manifest-sha",
               "manifest-count-low", "manifest-count-high", "manifest-level"]


def apply(fault: str, directory: Path) -> tuple[str, int]:
    """Corrupt shard 1 of ``directory``; the pattern an error must match and the samples it loses."""
    shard = directory / "shard-00001.tar"
    if fault == "truncate":
        shard.write_bytes(shard.read_bytes()[: shard.stat().st_size * 3 // 4])
        return r"shard-00001\.tar.*sha256 mismatch.*(missing|sample)", 1
    if fault.startswith("flip-"):
        key = flip(shard, {"frames": "frames.pngs", "arrays": "arrays.npz", "meta": "meta.json"}[fault[5:]])
        return rf"shard-00001\.tar.*{key}", 1
    if fault == "relabel-meta":
        return rf"shard-00001\.tar.*{relabel(shard)}", 1
    if fault == "delete":
        shard.unlink()
        return r"shard-00001\.tar: missing", 2
    manifest = json.loads((directory / "manifest.json").read_text())
    entry = manifest["shards"][1]
    if fault == "manifest-sha":
        entry["sha256"] = "0" * 64
        pattern, lost = r"shard-00001\.tar.*checksum was edited", 2
    elif fault == "manifest-count-low":
        entry["samples"] = 1
        pattern, lost = r"shard-00001\.tar: 2 samples, the manifest lists 1", 0
    elif fault == "manifest-count-high":
        entry["samples"] = 3
        pattern, lost = r"shard-00001\.tar: 2 samples, the manifest lists 3", 1
    else:  # manifest-level: level names swapped
        manifest["levels"][0]["name"], manifest["levels"][1]["name"] = (manifest["levels"][1]["name"],
                                                                      manifest["levels"][0]["name"])
        pattern, lost = r"shard-0000\d\.tar: sample .*mislabelled", None
    (directory / "manifest.json").write_text(json.dumps(manifest))
    return pattern, lost


@pytest.mark.slow
@pytest.mark.parametrize("fault", CORRUPTIONS)
def test_every_corruption_is_recovered_or_named(dataset: Path, tmp_path: Path, fault: str) -> None:
    bad = copy_dataset(dataset, tmp_path / "bad")
    pattern, lost = apply(fault, bad)
    with pytest.raises(SystemExit, match=pattern):
        cli.main(["check-data", str(bad)])
    if lost is None:  # a manifest-only fault the shards cannot show: check-data reports it
        return
    with pytest.raises(DataError, match=r"shard-00001\.tar"):
        clips(bad)
    good, loader = clips(bad, on_error="skip")
    present = 6 if fault == "manifest-count-high" else 6 - lost  # a listed sample that never existed is lost
    assert sum(loader.skipped.values()) == lost and len(good) == present
    assert all(c["level"] == int(c["key"].split("-L")[1][:2]) for c in good)


@pytest.mark.slow
def test_full_tmpfs_during_a_shard_write(tmp_path: Path) -> None:
    """A real size-limited file system (a 256 KiB tmpfs; needs mount rights, else skipped)."""
    mount = tmp_path / "small"
    mount.mkdir()
    if subprocess.run(["mount", "-t", "tmpfs", "-o", "size=256k", "tmpfs", str(mount)], capture_output=True).returncode:
        pytest.skip("cannot mount a tmpfs here")
    try:
        with pytest.raises(OSError, match=rf"no space left on device while writing {mount}/shard-00000\.tar"):
            collect.run(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), {
                "env": "offroad-2ag", "out_dir": str(mount), "episodes": 6, "episodes_per_shard": 6,
                "pilot_episodes": 0, "overrides": {"max_steps": 60, "map_size": 24}, "resolution": 128,
                "levels": [{"name": "random", "kind": "random"}, {"name": "expert"}]})))
        assert not (mount / "shard-00000.tar").exists() and not [p for p in mount.iterdir() if ".tmp" in p.name]
        from marl_vlcm.checkpoint import save_checkpoint

        with pytest.raises(OSError, match=rf"no space left on device while writing {mount}/checkpoint\.pt"):
            save_checkpoint(mount / "checkpoint.pt", {"weights": torch.zeros(200_000)})
    finally:
        subprocess.run(["umount", str(mount)], check=False)


@pytest.mark.slow
def test_non_finite_data_is_refused_when_collected_and_when_loaded(dataset: Path, tmp_path: Path,
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A NaN observation is never written as good, and one in a shard (with matching checksums) is named."""
    import numpy as np

    from marl_vlcm.data import decode_episode, encode_episode, read_samples, sample_digest, sha256

    bad = copy_dataset(dataset, tmp_path / "bad")
    shard = bad / "shard-00001.tar"
    samples = list(read_samples(str(shard)))
    episode = decode_episode(samples[1], str(shard))
    episode.obs = episode.obs.copy()
    episode.obs[3, 0, 0] = np.nan
    samples[1] = encode_episode(samples[1]["__key__"], episode)
    samples = [{k: v for k, v in sample.items() if k == "__key__" or not k.startswith("__")} for sample in samples]
    from marl_vlcm.data import write_shard

    write_shard(str(shard), samples)
    manifest = json.loads((bad / "manifest.json").read_text())
    manifest["shards"][1].update(sha256=sha256(str(shard)), bytes=shard.stat().st_size,
                                 sample_sha256={s["__key__"]: sample_digest(s) for s in samples})
    (bad / "manifest.json").write_text(json.dumps(manifest))
    key = samples[1]["__key__"]
    with pytest.raises(DataError, match=rf"shard-00001\.tar: sample '{key}': .*obs holds non-finite values"):
        clips(bad)
    good, loader = clips(bad, on_error="skip")
    assert sum(loader.skipped.values()) >= 1 and all(torch.isfinite(c["obs"]).all() for c in good)
    original = collect.record_episode

    def poisoned(env, policy, seed, frames=True):
        episode = original(env, policy, seed, frames)
        episode.rewards[:] = np.inf
        return episode

    monkeypatch.setattr(collect, "record_episode", poisoned)
    out = tmp_path / "poisoned"
    with pytest.raises(ValueError, match="rewards holds non-finite values"):
        collect.run(OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), {
            "env": "offroad-2ag", "out_dir": str(out), "episodes": 2, "episodes_per_shard": 2, "pilot_episodes": 0,
            "overrides": {"max_steps": 6, "map_size": 24}, "levels": [{"name": "random", "kind": "random"},
                                                                      {"name": "expert"}]})))
    assert not list(out.glob("shard-*"))


@pytest.mark.slow
@pytest.mark.parametrize("lr", ["actor.lr=1e30", "critic.lr=1e30"])
def test_mappo_divergence_of_one_network_is_stopped(tmp_path: Path, capsys: pytest.CaptureFixture, lr: str) -> None:
    from marl_vlcm.checkpoint import non_finite_tensors

    run_dir = tmp_path / "diverged"
    capsys.readouterr()
    try:
        cli.main([*TRAIN, f"run_dir={run_dir}", lr, "total_frames=800"])
    except SystemExit as exit:
        assert exit.code != 0 and re.search(r"non-finite values at iteration \d+", capsys.readouterr().err)
    if (run_dir / "checkpoint.pt").exists():  # whatever was saved is finite, and so is what it reports
        assert not non_finite_tensors(learner(run_dir))
    if (run_dir / "summary.json").exists():
        summary = json.loads((run_dir / "summary.json").read_text())
        assert all(np.isfinite(v) for h in summary["curve"] for k, v in h.items() if k.startswith("train/loss"))


@pytest.mark.slow
@pytest.mark.parametrize("at", [1, 2])
def test_pretrain_nan_at_any_step_keeps_the_last_good_checkpoint(dataset: Path, tmp_path: Path,
                                                                 monkeypatch: pytest.MonkeyPatch, at: int) -> None:
    """Parameters poisoned after step ``at``: the run stops, and the checkpoint on disk is the last good one."""
    from marl_vlcm.checkpoint import non_finite_tensors
    from marl_vlcm.critics.vlcm import trainer as trainer_module

    run_dir = tmp_path / "nan"
    original = trainer_module.VlcmTrainer.save

    def poisoned_save(self, stream=None):
        if self.step == at:
            with torch.no_grad():
                self.params[0].fill_(float("nan"))
        return original(self, stream)

    monkeypatch.setattr(trainer_module.VlcmTrainer, "save", poisoned_save)
    with pytest.raises(SystemExit):
        cli.main([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run_dir}"])
    if at == 1:
        assert not (run_dir / "trainer_state.pt").exists() and not (run_dir / "checkpoint").exists()
    else:
        state = torch.load(run_dir / "trainer_state.pt", weights_only=True)
        assert state["step"] == at - 1 and not non_finite_tensors(state["model"])
        assert not non_finite_tensors(critic_tensors(run_dir))


# -- compare and the grid runner: reuse, stale runs, fingerprints, plot-sweep, validation -----------------
# (issue 33 items 1, 2, 4, 6, 9 and compare's part of 10; the reuse rule: :mod:`marl_vlcm.experiments.grid`'s docstring)

GRID_TRAIN = ["algorithm.minibatches=2", "algorithm.epochs=1", "actor.hidden=[16]"]


def grid_in_process(job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False,
                    **_: object) -> None:
    """``grid.run_job`` without a subprocess (the same CLI, minus an interpreter start per run)."""
    cli.main([job, *args])


def tiny_compare(root: Path, mlp_checkpoint: Path | None = None, **kw):
    from marl_vlcm.experiments.compare import CompareConfig, CompareTask
    from marl_vlcm.experiments.compare.config import CompareEnv

    settings = dict(run_dir=str(root), mlp_checkpoint=None if mlp_checkpoint is None else str(mlp_checkpoint),
                    tasks=[CompareTask("offroad-2ag", "offroad-2ag", "id", {"map_size": 24})], critics=["mlp"],
                    seeds=[0], total_frames=80, frames_per_batch=40, env=CompareEnv(num_envs=2, max_steps=10),
                    eval_episodes=2, eval_points=2, reference_episodes=1, bootstrap_reps=20,
                    train_overrides=list(GRID_TRAIN))
    return CompareConfig(**{**settings, **kw})


def model_card_checkpoint(path: Path) -> Path:
    """An MLP critic checkpoint with a model card (``README.md``) beside its weights and config."""
    from marl_vlcm.critics.mlp.config import MlpCriticConfig
    from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained

    torch.manual_seed(0)
    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    save_pretrained(path, ObservationValueNet(cfg), cfg, {"note": "untrained"})
    (path / "README.md").write_text("# model card\n")
    return path


@pytest.fixture(scope="module")
def compared(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    """A finished tiny comparison (mlp and mlp-pretrained, seed 0, with evaluation): ``(root, checkpoint)``."""
    from marl_vlcm.experiments import compare, grid

    root = tmp_path_factory.mktemp("grid-faults")
    checkpoint = model_card_checkpoint(root / "mlp-checkpoint")
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(grid, "run_job", grid_in_process)
        compare.run(tiny_compare(root / "run", checkpoint, critics=["mlp", "mlp-pretrained"]))
    return root, checkpoint


def copied(compared: tuple[Path, Path], tmp_path: Path) -> Path:
    shutil.copytree(compared[0] / "run", tmp_path / "run")
    return tmp_path / "run"


def other_code(run_dir: Path) -> None:
    """Make a finished run's code record say that other code made it (as an edit of a module it imported
    would): its train module's digest is no module's of this code."""
    saved = run_dir / "code.json"
    code = json.loads(saved.read_text())
    saved.write_text(json.dumps({**code, "modules": {**code["modules"], "marl_vlcm.jobs.train": "0" * 64}}))


def test_compare_reruns_a_run_whose_evaluation_changed(compared, tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """33.1: the evaluation flipped to sampled actions (``deterministic=False``) with the train metrics of
    iteration 1 unchanged: the replay covers the evaluation, so the run is rerun, not reused."""
    import functools

    from marl_vlcm.algorithms import evaluation
    from marl_vlcm.experiments import compare, grid
    from marl_vlcm.jobs import train as train_job

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    before = json.loads((run_dir / "summary.json").read_text())
    other_code(run_dir)
    monkeypatch.setattr(grid, "run_job", grid_in_process)
    monkeypatch.setattr(train_job, "evaluate", functools.partial(evaluation.evaluate, deterministic=False))
    results = compare.run(tiny_compare(run, checkpoint, replay=True))
    log = (run / "compare.log").read_text()
    assert "its replay differs in eval/" in log and "train/loss_critic" not in log.split("its replay differs in")[1]
    assert json.loads((run_dir.with_name("seed0.stale1") / "summary.json").read_text()) == before  # kept
    after = json.loads((run_dir / "summary.json").read_text())
    assert [p.get("eval/team_return") for p in after["curve"]] != [p.get("eval/team_return") for p in before["curve"]]
    assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["final"] == [after["curve"][-1]["eval/team_return"]]


def test_compare_refuses_a_vlcm_critic_without_its_checkpoint(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """33.2: ``critics=[mlp,vlcm-frozen]`` without ``checkpoint=`` is refused before any work, as
    ``mlp-pretrained`` without ``mlp_checkpoint=`` is (it would train an untrained VLCM)."""
    for critic, setting in (("vlcm-frozen", "checkpoint"), ("vlcm-lora", "checkpoint"),
                            ("mlp-pretrained", "mlp_checkpoint")):
        fails(["compare", f"critics=[mlp,{critic}]", f"run_dir={tmp_path / critic}", "report_only=true"], capsys,
              f"critic {critic} needs {setting}=")
        assert not any((tmp_path / critic).rglob("*"))  # nothing written (Hydra made the folder)


def test_stale_runs_get_numbered_folders_and_are_never_replaced(compared, tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    """33.4: code edited (the run moves aside), then reverted (the new run moves aside): both old runs are
    kept, in ``seed0.stale1`` and ``seed0.stale2``."""
    from marl_vlcm import provenance
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    original = json.loads((run_dir / "summary.json").read_text())
    digests = provenance.package_digests
    train = "marl_vlcm.jobs.train"
    monkeypatch.setattr(grid, "run_job", grid_in_process)
    # the edit of a module the run imported (its digest today is another), with no replay: rerun, the original kept
    imported = provenance.imported_modules
    monkeypatch.setattr(provenance, "package_digests", lambda root=None: {**digests(root), train: "edited"})
    monkeypatch.setattr(provenance, "imported_modules", lambda: {**imported(), train: "edited"})
    compare.run(tiny_compare(run, checkpoint, replay=False))
    assert "code changed (train: marl_vlcm.jobs.train) and no replay check" in (run / "compare.log").read_text()
    monkeypatch.setattr(provenance, "package_digests", digests)
    monkeypatch.setattr(provenance, "imported_modules", imported)
    compare.run(tiny_compare(run, checkpoint, replay=False))  # the revert: rerun, the edited run kept
    code = lambda folder: json.loads((run_dir.with_name(folder) / "code.json").read_text())["modules"][train]  # noqa: E731
    assert json.loads((run_dir.with_name("seed0.stale1") / "summary.json").read_text()) == original
    assert code("seed0.stale1") == code("seed0") == digests()[train] and code("seed0.stale2") == "edited"
    assert not run_dir.with_name("seed0.stale3").exists()


def test_a_checkpoint_fingerprint_ignores_its_model_card(compared, tmp_path: Path,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    """33.6: ``evaluate-critic`` rewriting a checkpoint's model card does not make compare rerun its runs;
    a change to its weights or config does."""
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    fingerprint = grid.checkpoint_fingerprint(checkpoint)
    (checkpoint / "README.md").write_text("# model card\n\n| Table II | ... |\n")  # what evaluate-critic writes
    assert grid.checkpoint_fingerprint(checkpoint) == fingerprint
    monkeypatch.setattr(grid, "run_job", lambda *a, **k: pytest.fail("a run was started"))
    compare.run(tiny_compare(run, checkpoint, critics=["mlp", "mlp-pretrained"]))
    assert not list(run.rglob("*.stale*"))
    edited = Path(shutil.copytree(checkpoint, tmp_path / "edited"))
    assert grid.checkpoint_fingerprint(edited) == fingerprint
    config = json.loads((edited / "config.json").read_text())
    (edited / "config.json").write_text(json.dumps({**config, "hidden": [32]}))
    assert grid.checkpoint_fingerprint(edited) != fingerprint
    (edited / "config.json").write_text(json.dumps(config))
    (edited / "model.safetensors").write_bytes((edited / "model.safetensors").read_bytes()[:-4] + b"\0\0\0\0")
    assert grid.checkpoint_fingerprint(edited) != fingerprint


def test_plot_sweep_leaves_out_stale_runs_and_splits_settings(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """33.9: over a compare folder, ``.stale*`` runs are not averaged in, runs on the same env with other
    settings (a terrain) are not merged, and a metric key no run logged is refused, naming the logged ones."""
    from marl_vlcm.experiments import plot_sweep

    def fake_run(folder: Path, terrain: int, gamma: float, value: float) -> None:
        folder.mkdir(parents=True)
        curve = [{"frames": 40, "iteration": 1, "train/team_return": value}]
        (folder / "summary.json").write_text(json.dumps({"label": "offroad-3ag critic=mlp", "curve": curve}))
        (folder / "config.yaml").write_text(OmegaConf.to_yaml({
            "seed": int(folder.name[4]), "run_dir": str(folder),
            "env": {"name": "offroad-3ag", "overrides": {"terrain_seed": terrain}}, "algorithm": {"gamma": gamma}}))

    root = tmp_path / "compare"
    for seed in (0, 1):
        fake_run(root / "t0" / "mlp" / f"seed{seed}", 0, 0.9, 1.0)
        fake_run(root / "t7" / "mlp" / f"seed{seed}", 7, 0.9, 5.0)
    fake_run(root / "t0" / "mlp" / "seed0.stale1", 0, 0.99, 100.0)
    groups = plot_sweep.sweep_groups(root)
    assert {label: sorted(p.relative_to(root).as_posix() for p in runs) for label, runs in groups.items()} == {
        "offroad-3ag critic=mlp env.overrides.terrain_seed=0": ["t0/mlp/seed0", "t0/mlp/seed1"],
        "offroad-3ag critic=mlp env.overrides.terrain_seed=7": ["t7/mlp/seed0", "t7/mlp/seed1"]}
    fails(["plot-sweep", f"root={root}", "key=eval/nope"], capsys,
          r"key='eval/nope' is invalid: .*valid: train/team_return")
    assert not (root / "sweep.png").exists()
    cli.main(["plot-sweep", f"root={root}"])
    assert (root / "sweep.png").stat().st_size > 0


@pytest.mark.parametrize("bad, message", [
    (["frames_per_batch=-40"], r"frames_per_batch=-40 is invalid; valid: a positive integer"),
    (["env.num_envs=3"],
     r"frames_per_batch=40 is invalid: it must be a multiple of env.num_envs \* collector.workers = 3"),
    (["tasks=[{name: x, env: offroad-3agg, split: id}]"], r"offroad-3agg.*(valid|[Aa]vailable)"),
    (["seeds=[-1]"], r"seeds=\[-1\] is invalid; valid: one or more integers >= 0"),
    (["total_frames=10"], r"total_frames=10 is invalid: less than one batch"),
    (["total_frames=100"], r"total_frames=100 is invalid: it must be a multiple of frames_per_batch = 40 .*"
                           r"nearest valid: 80 or 120"),
    (["tasks=[{name: x, env: offroad-2ag, split: idd}]"], r"split='idd' is invalid; valid: id, ood"),
], ids=["negative-batch", "indivisible-envs", "unknown-env", "negative-seed", "under-one-batch", "cut-budget",
        "misspelt-split"])
def test_compare_validates_every_argument_and_its_runs_before_the_first_run(tmp_path: Path, bad: list[str],
                                                                            message: str, capsys: pytest.CaptureFixture,
                                                                            monkeypatch: pytest.MonkeyPatch) -> None:
    """33.10 (compare): each bad argument is refused up front with the bad value and what is valid, not
    inside a child with "see train.log"."""
    from marl_vlcm.experiments import grid

    monkeypatch.setattr(grid, "run_job", lambda *a, **k: pytest.fail("a run was started"))
    tiny = ["critics=[mlp]", "seeds=[0]", "total_frames=80", "frames_per_batch=40", "env.num_envs=2",
            "env.max_steps=10",
            "eval_episodes=2", "eval_points=2", "tasks=[{name: t, env: offroad-2ag, split: id}]"]
    args = [a for a in tiny if a.split("=")[0] not in {b.split("=")[0] for b in bad}] + bad
    fails(["compare", f"run_dir={tmp_path / 'run'}", *args], capsys, message)
    assert not any((tmp_path / "run").rglob("*"))  # refused before anything was written (Hydra made the folder)


def test_a_garbled_summary_is_named_and_the_run_is_not_reused(compared, tmp_path: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    """33.10 (compare): a garbled ``summary.json`` is named and counts as not finished: the run resumes from
    its checkpoint (never "reuse ... finished", never a crash)."""
    from marl_vlcm.experiments import compare, grid

    root, checkpoint = compared
    run = copied(compared, tmp_path)
    run_dir = run / "offroad-2ag" / "mlp" / "seed0"
    finished = json.loads((run_dir / "summary.json").read_text())
    (run_dir / "summary.json").write_text('{"curve": [{"frames": 40, "train/team_ret')
    started = []
    monkeypatch.setattr(grid, "run_job",
                        lambda job, args, *a, **k: (started.append(args), grid_in_process(job, args, *a)))
    with pytest.raises(SystemExit, match="no run of this grid is finished"):
        compare.run(tiny_compare(run, checkpoint, report_only=True))
    results = compare.run(tiny_compare(run, checkpoint))
    log = (run / "compare.log").read_text()
    assert f"{run_dir / 'summary.json'} is not valid JSON" in log and "counts as not finished" in log
    assert f"reuse {run_dir}" not in log and f"resume {run_dir}" in log
    assert len(started) == 1 and "resume=true" in started[0]
    assert json.loads((run_dir / "summary.json").read_text())["curve"] == finished["curve"]
    assert results["tasks"]["offroad-2ag"]["critics"]["mlp"]["seeds"] == [0]
# == nothing overwritten, no code run, every argument checked before work ===================================
# (the run directory guard, trust_remote_code=False at every transformers entry point, validation first)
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


def tiny_mlp(directory: Path) -> Path:
    """A ``pretrain-mlp`` checkpoint (untrained weights) for ``critic=mlp critic.checkpoint=``."""
    from marl_vlcm.critics.mlp.config import MlpCriticConfig
    from marl_vlcm.critics.mlp.model import ObservationValueNet, save_pretrained

    cfg = MlpCriticConfig(inputs="observations", hidden=[16])
    return save_pretrained(directory, ObservationValueNet(cfg), cfg, {"steps": 0})


@pytest.fixture(scope="module")
def vlcm_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_vlcm(tmp_path_factory.mktemp("vlcm") / "checkpoint")


@pytest.fixture(scope="module")
def mlp_checkpoint(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tiny_mlp(tmp_path_factory.mktemp("mlp") / "checkpoint")


def tree(directory: Path) -> dict[str, str]:
    """sha256 of every file under ``directory`` (what a rejected command must leave as it was)."""
    return {str(p.relative_to(directory)): digest(p) for p in sorted(directory.rglob("*")) if p.is_file()}


# -- a finished run is continued or replaced only when asked -----------------------------------------------
def test_a_finished_train_run_is_not_overwritten(trained: Path, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    run_dir = Path(shutil.copytree(trained, tmp_path / "finished"))
    before = tree(run_dir)
    fails([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80"], capsys,
          r"holds a finished `marl-vlcm train` run \(summary.json, checkpoint.pt\); "
          r"rerun with resume=true.*overwrite=true")
    fails([*TRAIN, f"run_dir={run_dir}", "total_frames=80", "resume=true", "overwrite=true"], capsys,
          "resume=true and overwrite=true contradict each other")
    assert tree(run_dir) == before
    (run_dir / "summary.json").unlink()  # killed after a checkpoint: unfinished, still not replaced silently
    fails([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80"], capsys,
          r"holds an unfinished `marl-vlcm train` run \(checkpoint.pt, no summary.json\)")
    (run_dir / "checkpoints").mkdir()
    (run_dir / "checkpoints" / "frames_0000000999.pt").write_bytes(b"old run")
    cli.main([*TRAIN, f"run_dir={run_dir}", "seed=5", "total_frames=80", "overwrite=true"])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert (summary["seed"], summary["frames"]) == (5, 80)
    assert not (run_dir / "checkpoints").exists()  # nothing of the old run passes for the new one's
    assert torch.load(run_dir / "checkpoint.pt", weights_only=True)["config"]["seed"] == 5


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


# -- no job writes into another job's outputs ------------------------------------------------------------------
def test_jobs_refuse_another_jobs_outputs(dataset: Path, trained: Path, tmp_path: Path,
                                          capsys: pytest.CaptureFixture) -> None:
    data = copy_dataset(dataset, tmp_path / "data")
    run = Path(shutil.copytree(trained, tmp_path / "run"))
    data_before, run_before = tree(data), tree(run)
    fails([*TRAIN, f"run_dir={data}"], capsys,
          rf"run_dir={data} holds the outputs of a `marl-vlcm collect` run "
          r"\(collect.json, manifest.json, shard-\*.tar\)")
    fails([*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={run}"], capsys,
          r"holds the outputs of a `marl-vlcm train` run \(checkpoint.pt\)")
    fails([*COLLECT, f"out_dir={run}", "pilot_episodes=0", *LEVELS], capsys,
          r"holds the outputs of a `marl-vlcm train` run \(checkpoint.pt\)")
    fails(["compare", f"run_dir={data}", "critics=[mlp]", "seeds=[0]", "total_frames=80", "frames_per_batch=40",
           "env.num_envs=2", "env.max_steps=10", "eval_points=2"], capsys,
          r"holds the outputs of a `marl-vlcm collect` run")
    assert tree(data) == data_before and tree(run) == run_before
    # a job that does not own its folder (evaluation, plots) leaves the owner's config.yaml alone
    cli.main(["evaluate-policy", f"checkpoint={run / 'checkpoint.pt'}", "episodes=1", "video=false", f"run_dir={run}"])
    assert (run / "config.yaml").read_bytes() == (trained / "config.yaml").read_bytes()
    assert OmegaConf.load(run / "evaluate-policy.config.yaml").episodes == 1


# -- pretrain resume=true checks the data -----------------------------------------------------------------------
def test_pretrain_resume_refuses_other_data_and_a_rerun_keeps_the_run(dataset: Path, tmp_path: Path,
                                                                     capsys: pytest.CaptureFixture) -> None:
    from marl_vlcm.hub import read_card

    data = copy_dataset(dataset, tmp_path / "data")
    old = digest(data / "manifest.json")
    run_dir = tmp_path / "pretrained"
    job = [*PRETRAIN, f"data.train=[{data}]", f"run_dir={run_dir}", "steps=1"]
    cli.main(job)
    card = read_card(run_dir / "checkpoint")
    assert card["data"]["manifest_sha256"] == {str(data): old}  # the model card names the data it was trained on
    assert old in (run_dir / "checkpoint" / "README.md").read_text()
    shutil.rmtree(data)
    collect_dataset(data, "seed=1")  # other episodes at the same path
    new = digest(data / "manifest.json")
    assert new != old
    before = tree(run_dir)
    fails([*job, "steps=2", "resume=true"], capsys,
          rf"training data differs from the data .* was trained on: {re.escape(str(data))}: manifest sha256 {old} at "
          rf"the start, {new} now")
    # a finished pretraining is not replaced without overwrite=true either
    fails(job, capsys, r"holds a finished `marl-vlcm pretrain` run \(summary.json, trainer_state.pt\)")
    assert tree(run_dir) == before
    cli.main([*job, "overwrite=true"])
    assert read_card(run_dir / "checkpoint")["data"]["manifest_sha256"] == {str(data): new}


# -- every argument is checked before anything is written -------------------------------------------------------
@pytest.mark.parametrize("args, pattern", [
    (["seed=-1"], r"seed=-1 is invalid: expected an int >= 0"),
    (["env.max_steps=0"], r"env.max_steps=0 is invalid: expected a positive int"),
    (["checkpoint_every=0"], r"checkpoint_every=0 is invalid: expected a positive int"),
    (["algorithm.gamma=2"], r"algorithm.gamma=2.0 is invalid: expected a number in \(0, 1\]"),
    (["actor.lr=-1"], r"actor.lr=-1.0 is invalid: expected a positive learning rate"),
    (["critic.lr=0"], r"critic.lr=0.0 is invalid: expected a positive learning rate"),
    (["critic.checkpoint=VLCM"], r"critic.checkpoint=.* is an MA-VLCM checkpoint \(marl-vlcm pretrain\), not a "
                                 r"pretrain-mlp one: use critic=vlcm"),
    (["critic=vlcm", "critic.checkpoint=MLP"],
     r"is a pretrain-mlp checkpoint, not an MA-VLCM one: use it with critic=mlp"),
])
def test_train_checks_every_argument_before_writing(args: list[str], pattern: str, vlcm_checkpoint: Path,
                                                    mlp_checkpoint: Path, tmp_path: Path,
                                                    capsys: pytest.CaptureFixture) -> None:
    args = [a.replace("VLCM", str(vlcm_checkpoint)).replace("MLP", str(mlp_checkpoint)) for a in args]
    run_dir = tmp_path / "run"
    train = [a for a in TRAIN if "critic=vlcm" not in args or not a.startswith("critic.")]  # MLP-only keys
    fails([*train, f"run_dir={run_dir}", *args], capsys, pattern)
    assert not run_dir.exists() or not any(run_dir.iterdir())  # nothing written (Hydra makes the folder)


@pytest.mark.parametrize("job, args, pattern", [
    ("collect", ["seed=-1"], r"seed=-1 is invalid: expected an int >= 0"),
    ("pretrain", ["seed=-1"], r"seed=-1 is invalid"),
    ("pretrain", ["lr=-1"], r"lr=-1.0 is invalid: expected a positive learning rate"),
    ("pretrain", ["batch_size=3"], r"batch_size=3 is invalid: expected a multiple of micro_batch=2"),
    ("pretrain", ["checkpoint_every=0"], r"checkpoint_every=0 is invalid: expected a positive int"),
    ("evaluate-policy", ["episodes=0"], r"episodes=0 is invalid: expected a positive int"),
    ("evaluate-policy", ["checkpoint=STATE"], r"checkpoint=.*trainer_state.pt is not a marl-vlcm train checkpoint "
                                              r"but a marl-vlcm pretrain trainer state"),
    ("evaluate-critic", ["checkpoint=BARE"], r"records no convention, horizon, gamma in its config.json: a bare "
                                             r"save_pretrained folder"),
    ("evaluate-critic", ["checkpoint=NAN"], r"holds 1 non-finite tensor\(s\) \(model.safetensors: value_head.weight\)"),
    ("evaluate-critic", ["checkpoint=BADJSON"], r"BADJSON.config.json is not valid JSON"),
    ("evaluate-critic", ["checkpoint=TRUNCATED"], r"TRUNCATED.model.safetensors is not a readable safetensors file"),
])
def test_jobs_check_every_argument_before_writing(job: str, args: list[str], pattern: str, dataset: Path,
                                                  trained: Path, vlcm_checkpoint: Path, tmp_path: Path,
                                                  capsys: pytest.CaptureFixture) -> None:
    from safetensors.torch import load_file, save_file

    out = tmp_path / "out"
    checkpoint = tmp_path / args[0].partition("=")[2]
    if args[0] == "checkpoint=STATE":  # what marl-vlcm pretrain writes beside its critic
        from marl_vlcm.checkpoint import save_checkpoint

        checkpoint = tmp_path / "pre" / "trainer_state.pt"
        save_checkpoint(checkpoint, {"step": 1, "ema": {}, "model": {}, "optimizer": {}, "config": {}})
    elif args[0] == "checkpoint=BARE":
        tiny_vlcm(checkpoint, card=None)
    elif args[0] in ("checkpoint=NAN", "checkpoint=BADJSON", "checkpoint=TRUNCATED"):
        shutil.copytree(vlcm_checkpoint, checkpoint)
        weights = checkpoint / "model.safetensors"
        if args[0] == "checkpoint=NAN":
            state = load_file(str(weights))
            state["value_head.weight"][0, 0] = float("nan")
            save_file(state, str(weights), metadata={"format": "pt"})
        elif args[0] == "checkpoint=BADJSON":
            (checkpoint / "config.json").write_text((checkpoint / "config.json").read_text()[:-40])
        else:
            weights.write_bytes(weights.read_bytes()[:100])
    before = tree(checkpoint) if checkpoint.is_dir() else {}
    base = {"collect": [*COLLECT, f"out_dir={out}", "pilot_episodes=0", *LEVELS],
            "pretrain": [*PRETRAIN, f"data.train=[{dataset}]", f"run_dir={out}"],
            "evaluate-policy": ["evaluate-policy", f"checkpoint={trained / 'checkpoint.pt'}", "video=false",
                                f"run_dir={out}"],
            "evaluate-critic": ["evaluate-critic", f"checkpoint={checkpoint}", "~splits",
                                f"+splits={{id: [{dataset}]}}", "clips=4", "bootstrap_resamples=10",
                                "adapt_episodes=[]", f"run_dir={out}"]}[job]
    if args[0].startswith("checkpoint="):
        args = [f"checkpoint={checkpoint}"]
    fails([*base, *args], capsys, pattern)
    assert not out.exists() or not any(out.iterdir())  # nothing written: no config.yaml, collect.json, evaluation
    if before:
        assert tree(checkpoint) == before  # the model card was not rewritten


# -- loading a critic or a backbone never runs code shipped with it (the fixture: conftest.py) ---------
@pytest.mark.parametrize("critic_on_a_backbone_with_code", ["config", "tokenizer"], indirect=True)
def test_loading_a_critic_runs_no_code_of_its_backbone(critic_on_a_backbone_with_code: tuple[Path, Path]) -> None:
    from marl_vlcm.critics.vlcm.model import VisionLanguageCritic, load_critic

    checkpoint, marker = critic_on_a_backbone_with_code
    for load in (load_critic, VisionLanguageCritic.from_pretrained):
        with pytest.raises(ValueError, match=r"needs its own Python code to load .*marl-vlcm never runs code from a "
                                             r"model \(trust_remote_code=False\)"):
            load(checkpoint)
    assert not marker.exists()


def run_on_a_terminal(command: list[str], timeout: float) -> tuple[int | None, str]:
    """Run ``command`` with a pseudo-terminal as stdin, stdout and stderr (so a library that asks the user
    would prompt and wait); ``(exit code or None when it was still waiting at timeout, its output)``."""
    import pty
    import select

    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
           "OMP_NUM_THREADS": "1"}
    controller, terminal = pty.openpty()
    process = subprocess.Popen(command, stdin=terminal, stdout=terminal, stderr=terminal, env=env, close_fds=True)
    os.close(terminal)
    output, deadline = b"", time.monotonic() + timeout
    while time.monotonic() < deadline:
        ready, _, _ = select.select([controller], [], [], 0.2)
        if ready:
            try:
                chunk = os.read(controller, 65536)
            except OSError:  # the child closed the terminal
                break
            if not chunk:
                break
            output += chunk
        elif process.poll() is not None:
            break
    try:
        code = process.wait(timeout=max(1.0, deadline - time.monotonic()))
    except subprocess.TimeoutExpired:
        process.kill()
        process.wait()
        code = None
    os.close(controller)
    return code, output.decode(errors="replace")


@pytest.mark.slow
@pytest.mark.parametrize("critic_on_a_backbone_with_code", ["config", "tokenizer"], indirect=True)
def test_evaluate_critic_on_a_terminal_runs_no_code_and_never_prompts(
        critic_on_a_backbone_with_code: tuple[Path, Path], dataset: Path, tmp_path: Path) -> None:
    checkpoint, marker = critic_on_a_backbone_with_code
    code, output = run_on_a_terminal(
        [sys.executable, "-m", "marl_vlcm.cli", "evaluate-critic", f"checkpoint={checkpoint}",
         "~splits", f"+splits={{id: [{dataset}]}}", "clips=4", "bootstrap_resamples=10", "adapt_episodes=[]",
         f"run_dir={tmp_path / 'evaluation'}"], timeout=120)
    assert code is not None, f"still waiting after 120 s (a prompt?):\n{output[-2000:]}"
    assert code != 0 and "marl-vlcm never runs code from a model" in output, output[-2000:]
    assert "[y/N]" not in output and not marker.exists()
    assert not (tmp_path / "evaluation" / "evaluation.json").exists()
