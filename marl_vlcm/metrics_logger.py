"""Run logging through TorchRL loggers: CSV always, wandb (offline unless told otherwise).

wandb gets one commit per iteration (all of an iteration's scalars in one ``log`` call, as BenchMARL does;
TorchRL's ``log_scalar`` would commit each scalar as its own step), a run name, group and tags that say
which job, world, critic and seed it is, and the run's files (evaluation video, final checkpoint) as
artifacts."""

from __future__ import annotations

import os
import shutil
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from marl_vlcm.io import atomic_path


@dataclass
class LoggerConfig:
    """CSV always; wandb offline unless ``wandb_mode=online`` (the ``logger`` of ``train`` and ``pretrain``)."""

    wandb: bool = True
    wandb_mode: str = "offline"
    project: str = "marl-vlcm"


class MetricsLogger:
    """Logs a dict of scalars per step to every configured TorchRL logger; saves the resolved config.

    TorchRL's CSV logger appends to the files in ``run_dir``: a fresh run (``resume_step=None``) starts
    them empty, and a resumed one keeps the rows up to its checkpoint's step only, so no CSV mixes runs
    or repeats a step."""

    def __init__(self, run_dir: Path, cfg: Any, config: dict[str, Any], resume_step: int | None = None, *,
                 job: str = "train", name: str | None = None, group: str | None = None,
                 tags: Sequence[str] = ()) -> None:
        """Args:
            run_dir: the run's directory (CSV under ``csv/``, wandb under ``wandb/``).
            cfg: a ``LoggerConfig`` (``wandb``, ``wandb_mode``, ``project``).
            config: the resolved config, saved with the run.
            resume_step: the checkpoint's step of a resumed run (``None``: a fresh run).
            job / name / group / tags: wandb's job type, run name (default: the folder's name), group and tags.
        """
        from torchrl.record.loggers import CSVLogger

        trim_csv(Path(run_dir) / "csv", resume_step)
        self.csv = CSVLogger(exp_name="csv", log_dir=str(run_dir))
        self.csv.log_hparams(config)
        self.wandb = None
        if cfg.wandb:
            from torchrl.record.loggers.wandb import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            self.name = name or Path(run_dir).name
            self.wandb = WandbLogger(exp_name=self.name, offline=cfg.wandb_mode != "online", save_dir=str(run_dir),
                                     project=cfg.project, config=config, group=group, tags=list(tags), job_type=job)

    def log(self, metrics: dict[str, float], step: int) -> None:
        """One row per call: a CSV value per scalar, one wandb commit for all of them at ``step``."""
        scalars = {name: float(value) for name, value in metrics.items()}
        for name, value in scalars.items():
            self.csv.log_scalar(name, value, step=step)
        if self.wandb is not None:
            self.wandb.experiment.log(scalars, step=int(step))

    def log_artifact(self, path: str | Path, kind: str) -> None:
        """Upload a file or folder of the run (``kind``: ``video``, ``model``, ...) as a wandb artifact; nothing
        without wandb or when it does not exist."""
        path = Path(path)
        if self.wandb is None or not path.exists():
            return
        import wandb

        artifact = wandb.Artifact(f"{self.name}-{path.stem}".replace("/", "-"), type=kind)
        artifact.add_dir(str(path)) if path.is_dir() else artifact.add_file(str(path))
        self.wandb.experiment.log_artifact(artifact)

    def close(self) -> None:
        if self.wandb is not None:
            self.wandb.experiment.finish()


def trim_csv(directory: Path, keep_until: int | None) -> None:
    """Drop an earlier run's CSV scalars: all of them (``keep_until=None``) or the rows logged after step
    ``keep_until`` (rows are ``step,value``)."""
    if keep_until is None:
        shutil.rmtree(directory, ignore_errors=True)
        return
    for path in directory.glob("scalars/**/*.csv"):
        rows = [row for row in path.read_text().splitlines() if row and float(row.split(",", 1)[0]) <= keep_until]
        with atomic_path(path) as tmp:
            tmp.write_text("".join(f"{row}\n" for row in rows))
