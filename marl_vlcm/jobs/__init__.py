"""Jobs behind ``marl-vlcm <job>``: each is a config dataclass plus ``run(cfg) -> result``."""

from __future__ import annotations


def logger_args(logger) -> list[str]:
    """A ``LoggerConfig`` as the overrides that pass it on to a child job (``logger.wandb=...`` and the rest)."""
    return [f"logger.wandb={str(logger.wandb).lower()}", f"logger.wandb_mode={logger.wandb_mode}",
            f"logger.project={logger.project}"]
