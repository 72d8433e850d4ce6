"""wandb in offline mode: one commit per MAPPO iteration, run name / group / tags from the run, artifacts."""

from __future__ import annotations

import struct
import time
from pathlib import Path

import pytest

from marl_vlcm import cli

TINY = ["env=rware-tiny-2ag", "critic=mlp", "seed=3", "total_frames=120", "frames_per_batch=40", "env.num_envs=2",
        "env.max_steps=10", "algorithm.epochs=1", "algorithm.minibatches=1", "actor.hidden=[8]", "critic.hidden=[8]",
        "eval.episodes=1", "logger.wandb=true", "logger.wandb_mode=offline"]


def wandb_records(path: Path) -> list:
    """The records of a ``.wandb`` transaction log (LevelDB-style 32 KiB blocks of checksummed chunks,
    after a 7-byte file header), parsed with wandb's own protobuf."""
    from wandb.proto import wandb_internal_pb2

    data, records, chunk, offset = path.read_bytes(), [], b"", 7
    while offset + 7 <= len(data):
        if 32768 - offset % 32768 < 7:  # a block's tail too short for a header is padding
            offset += 32768 - offset % 32768
            continue
        _, length, kind = struct.unpack("<IHB", data[offset:offset + 7])
        chunk += data[offset + 7:offset + 7 + length]
        offset += 7 + length
        if kind in (1, 4):  # FULL or LAST
            record = wandb_internal_pb2.Record()
            record.ParseFromString(chunk)
            records.append(record)
            chunk = b""
    return records


def test_wandb_offline_logs_one_step_per_iteration_with_run_names(tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("WANDB_MODE", "offline")
    monkeypatch.setenv("WANDB_INIT_TIMEOUT", "600")  # wandb's service starts slowly on a loaded machine
    run_dir = tmp_path / "run"
    cli.main(["train", *TINY, f"run_dir={run_dir}"])
    logs = list(run_dir.glob("wandb/offline-run-*/run-*.wandb"))
    assert len(logs) == 1, logs
    deadline = time.monotonic() + 180  # wandb's service may still be writing its log after finish()
    while True:
        records = wandb_records(logs[0])
        kinds = [r.WhichOneof("record_type") for r in records]
        if "exit" in kinds or time.monotonic() > deadline:
            break
        time.sleep(1)
    history = [r.history for r in records if r.WhichOneof("record_type") == "history"]
    assert [h.step.num for h in history] == [40, 80, 120], kinds  # one commit per iteration, at its frame count
    keys = {item.key or "/".join(item.nested_key) for item in history[0].item}
    assert {"train/loss_critic", "train/entropy", "time/fps"} <= keys
    run = next(r.run for r in records if r.WhichOneof("record_type") == "run")
    assert run.display_name == "rware-tiny-2ag-mlp-seed3" and run.run_group == "rware-tiny-2ag-mlp"
    assert run.job_type == "train" and list(run.tags) == ["train", "rware-tiny-2ag", "mlp", "seed3"]
    artifacts = {r.artifact.type for r in records if r.WhichOneof("record_type") == "artifact"}
    assert {"video", "model"} <= artifacts, kinds


def test_logger_settings_pass_through_compare_grid_and_pipeline() -> None:
    from marl_vlcm.experiments.compare import CompareConfig, CompareTask, train_config
    from marl_vlcm.experiments.critic_grid import CriticGridConfig
    from marl_vlcm.experiments.pipeline import PipelineConfig
    from marl_vlcm.jobs.train_config import LoggerConfig

    online = LoggerConfig(wandb=True, wandb_mode="online", project="team")
    config, _ = train_config(CompareConfig(logger=online), CompareTask(), "mlp", 0, Path("run"))
    assert config.logger == online
    assert not CompareConfig().logger.wandb  # off unless asked for
    pipeline = PipelineConfig()
    assert not CriticGridConfig().logger.wandb and not pipeline.pretrain.logger.wandb
    assert not pipeline.compare.logger.wandb
