"""``marl-vlcm plot-sweep root=DIR``: one learning-curve plot over every run below ``DIR``
(grouped by env and critic, mean and spread over seeds)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from omegaconf import MISSING

from marl_vlcm.plots import plot_sweep


@dataclass
class PlotSweepConfig:
    """Attributes:
        root: folder searched recursively for runs (``summary.json``).
        key: the curve to plot.
        run_dir: where ``sweep.png`` goes (default: ``root``).
    """

    root: str = MISSING
    key: str = "train/team_return"
    run_dir: str = "${root}"


def run(cfg: PlotSweepConfig) -> Path:
    """Write ``<run_dir>/sweep.png``; a ``ValueError`` says so when ``root`` holds no run."""
    runs = sorted(p.parent for p in Path(cfg.root).rglob("summary.json"))
    if not runs:
        raise ValueError(f"root={cfg.root!r} holds no run (no summary.json below it)")
    path = plot_sweep(runs, Path(cfg.run_dir) / "sweep.png", title=f"{len(runs)} runs under {cfg.root}", key=cfg.key)
    print(f"wrote {path}")
    return path


def register_configs() -> None:
    """Store :class:`PlotSweepConfig` as Hydra's ``plot-sweep`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="plot-sweep", node=PlotSweepConfig)
