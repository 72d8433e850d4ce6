"""Run logging through TorchRL loggers: CSV always, wandb (offline unless told otherwise)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

from torchrl.record.loggers import CSVLogger


class MetricsLogger:
    """Logs a dict of scalars per step to every configured TorchRL logger; saves the resolved config."""

    def __init__(self, run_dir: Path, cfg: Any, config: dict[str, Any]) -> None:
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
