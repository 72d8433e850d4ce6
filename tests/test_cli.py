"""Smoke tests of the ``marl-vlcm`` console command, one per job, with a tiny budget."""

from __future__ import annotations

import errno
import io
import os
import shutil
from pathlib import Path

import imageio.v3 as iio
import pytest
import torch

from marl_vlcm import cli

from conftest import (
    COLLECT,
    LEVELS,
    PRETRAIN,
    TRAIN,
    fails,
    tiny_vlcm,
    tree,
)


def test_demo_writes_videos_and_config(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    out = tmp_path / "demo"
    cli.main(["demo", "max_steps=8", "resolution=64", f"run_dir={out}"])
    for world in ("rware-tiny-2ag", "offroad-3ag"):
        video = iio.imread(out / f"{world}.gif")
        assert video.shape[0] == 9 and video.shape[1:3] == (64, 64)
    assert (out / "config.yaml").exists()
    assert (out / "overrides.yaml").read_text().splitlines() == ["- max_steps=8", "- resolution=64", f"- run_dir={out}"]
    assert "team return" in capsys.readouterr().out


def test_unknown_job_lists_valid_ones() -> None:
    with pytest.raises(SystemExit,
                       match="valid jobs: check-data, collect, compare, compare-tables, contrast-level, critic-grid, "
                             "critic-protocol, demo, evaluate-critic, evaluate-policy, keep-runs, language-ablations, "
                             "language-report, "
                             "pipeline, plot-sweep, pretrain, pretrain-budget, pretrain-mlp, protocol-variants, "
                             "rware-curves, train"):
        cli.main(["dmeo"])


@pytest.mark.parametrize("job", ["critic-protocol", "pretrain-budget", "protocol-variants", "rware-curves",
                                 "language-ablations", "language-report", "compare-tables", "contrast-level",
                                 "keep-runs"])
def test_research_jobs_show_their_typed_config(job: str, capsys: pytest.CaptureFixture) -> None:
    """Each research job of the experiments wing is a Hydra job: ``--cfg job`` prints its config, whose every
    field the config's docstring describes."""
    import dataclasses
    import importlib

    cli.main([job, "--cfg", "job"])
    shown = capsys.readouterr().out
    module = importlib.import_module(cli.JOBS[job])
    config = next(v for v in vars(module).values() if dataclasses.is_dataclass(v) and v.__module__ == module.__name__
                  and v.__name__.endswith("Config"))
    for f in dataclasses.fields(config):
        assert f"{f.name}:" in shown, f.name
        assert f.name in config.__doc__, f"{config.__name__}'s docstring does not describe {f.name}"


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


@pytest.mark.faults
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


@pytest.mark.faults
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
