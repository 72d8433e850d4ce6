"""``marl-vlcm plot-sweep root=DIR``: one learning-curve plot over every run below ``DIR`` (mean and spread
over seeds), one line per group of runs that differ in their seed only.

A run is a folder with a ``summary.json``; runs a grid moved aside (``seed0.stale1``: see
:mod:`marl_vlcm.grid`) are left out. Runs are grouped by their label (world and critic) and, where runs of
one label differ in other settings of their ``config.yaml`` (a terrain, a ``gamma``), by those settings too,
which the legend then names."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from marl_vlcm.grid import is_stale
from marl_vlcm.io import read_json

# settings that do not make two runs different experiments
SAME_EXPERIMENT = ("seed", "run_dir", "resume", "threads", "device", "checkpoint_every", "keep_checkpoints",
                   "collector.threads", "logger.", "defaults")
# curve entries that are not metrics
NOT_METRICS = ("frames", "iteration")


@dataclass
class PlotSweepConfig:
    """Attributes:
        root: folder searched recursively for runs (``summary.json``; ``.stale*`` folders left out).
        key: the curve to plot (a metric some run logged, e.g. ``eval/team_return``).
        run_dir: where ``sweep.png`` goes (default: ``root``).
    """

    root: str = MISSING
    key: str = "train/team_return"
    run_dir: str = "${root}"


def _settings(run: Path) -> dict[str, Any]:
    """A run's ``config.yaml`` as flat ``{dotted key: value}`` (empty without one), the seed-like settings out."""
    path = run / "config.yaml"
    if not path.is_file():
        return {}
    from omegaconf import OmegaConf

    flat: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict) and node:
            for key, value in node.items():
                walk(value, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = node if not isinstance(node, (list, dict)) else str(node)

    walk(OmegaConf.to_container(OmegaConf.load(path), resolve=False), "")
    return {k: v for k, v in flat.items() if not any(k == s or k.startswith(s) for s in SAME_EXPERIMENT)}


def sweep_groups(root: str | Path) -> dict[str, list[Path]]:
    """``{legend label: run folders}``: the runs below ``root`` (stale ones left out) grouped by their
    summary's label and the settings in which runs of one label differ."""
    runs = sorted(p.parent for p in Path(root).rglob("summary.json") if not is_stale(p.relative_to(root)))
    by_label: dict[str, list[tuple[Path, dict[str, Any]]]] = {}
    for run in runs:
        by_label.setdefault(read_json(run / "summary.json")["label"], []).append((run, _settings(run)))
    groups: dict[str, list[Path]] = {}
    for label, members in by_label.items():
        keys = sorted({k for _, s in members for k in s})
        differ = [k for k in keys if len({repr(s.get(k)) for _, s in members}) > 1]
        for run, settings in members:
            name = label + "".join(f" {k}={settings.get(k)}" for k in differ)
            groups.setdefault(name, []).append(run)
    return groups


def run(cfg: PlotSweepConfig) -> Path:
    """Write ``<run_dir>/sweep.png``; a ``ValueError`` says so when ``root`` holds no run or no run logged
    ``key`` (naming the keys they did log)."""
    from marl_vlcm.plots import plot_curves

    groups = sweep_groups(cfg.root)
    if not groups:
        raise ValueError(f"root={cfg.root!r} holds no run (no summary.json below it, stale runs left out)")
    curves = {label: [read_json(run / "summary.json")["curve"] for run in runs] for label, runs in groups.items()}
    logged = sorted({k for c in curves.values() for curve in c for point in curve for k in point} - set(NOT_METRICS))
    if cfg.key not in logged:
        raise ValueError(f"key={cfg.key!r} is invalid: no run below {cfg.root} logged it; valid: {', '.join(logged)}")
    runs = sum(len(r) for r in groups.values())
    path = plot_curves(dict(sorted(curves.items())), Path(cfg.run_dir) / "sweep.png",
                       title=f"{runs} runs under {cfg.root}", key=cfg.key)
    print(f"wrote {path}")
    return path


def register_configs() -> None:
    """Store :class:`PlotSweepConfig` as Hydra's ``plot-sweep`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="plot-sweep", node=PlotSweepConfig)
