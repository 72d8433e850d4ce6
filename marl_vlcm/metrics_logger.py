"""Run logging through TorchRL loggers: CSV always, wandb (offline unless told otherwise)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger

from marl_vlcm.io import atomic_path


class MetricsLogger:
    """Logs a dict of scalars per step to every configured TorchRL logger; saves the resolved config.

    TorchRL's CSV logger appends to the files in ``run_dir``: a fresh run (``resume_step=None``) starts
    them empty, and a resumed one keeps the rows up to its checkpoint's step only, so no CSV mixes runs
    or repeats a step."""

    def __init__(self, run_dir: Path, cfg: Any, config: dict[str, Any], resume_step: int | None = None) -> None:
        trim_csv(Path(run_dir) / "csv", resume_step)
        self.loggers = [CSVLogger(exp_name="csv", log_dir=str(run_dir))]
        if cfg.wandb:
            from torchrl.record.loggers.wandb import WandbLogger

            os.environ.setdefault("WANDB_SILENT", "true")
            self.loggers.append(WandbLogger(exp_name=run_dir.name, offline=cfg.wandb_mode != "online",
                                            save_dir=str(run_dir), project=cfg.project, config=config))
        self.loggers[0].log_hparams(config)

    def log(self, metrics: dict[str, float], step: int) -> None:
        for logger in self.loggers:
            for name, value in metrics.items():
                logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for logger in self.loggers[1:]:
            logger.experiment.finish()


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
