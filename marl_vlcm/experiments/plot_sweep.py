"""``marl-vlcm plot-sweep root=DIR``: one learning-curve plot over every run below ``DIR`` (mean and spread
over seeds), one line per group of runs that differ in their seed only.

A run is a folder with a ``summary.json`` holding a learning curve (a ``train`` run's); other jobs'
summaries beside them (a ``pretrain`` run in a pipeline folder) are skipped and counted, and runs a grid
moved aside (``seed0.stale1``: see :mod:`marl_vlcm.experiments.grid`) are left out. Runs are grouped by their label
(world and critic) and, where runs of one label differ in other settings of their ``config.yaml`` (a
terrain, a ``gamma``), by those settings too, which the legend then names. The root and the key are checked
(:func:`validate`) before anything is written."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import MISSING

from marl_vlcm.experiments.grid import is_stale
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


def find_runs(root: str | Path) -> tuple[list[Path], list[Path]]:
    """``(runs, skipped)`` below ``root``: the folders whose ``summary.json`` holds a learning curve and a label
    (a ``train`` run's), and those whose summary holds none (another job's, e.g. ``pretrain``); stale runs
    are in neither."""
    runs, skipped = [], []
    for path in sorted(Path(root).rglob("summary.json")):
        if is_stale(path.relative_to(root)):
            continue
        summary = read_json(path)
        is_run = isinstance(summary, dict) and isinstance(summary.get("curve"), list) and "label" in summary
        (runs if is_run else skipped).append(path.parent)
    return runs, skipped


def sweep_groups(root: str | Path, runs: list[Path] | None = None) -> dict[str, list[Path]]:
    """``{legend label: run folders}``: the runs below ``root`` (:func:`find_runs`, or ``runs``) grouped by
    their summary's label and the settings in which runs of one label differ."""
    runs = find_runs(root)[0] if runs is None else runs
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


@dataclass
class Sweep:
    """What :func:`validate` found below ``root``: the groups of runs, their curves, the skipped summaries."""

    groups: dict[str, list[Path]]
    curves: dict[str, list[list[dict[str, Any]]]]
    skipped: list[Path]


def validate(cfg: PlotSweepConfig) -> Sweep:
    """Fail before anything is written (the CLI's ``config.yaml`` included) on a ``root`` that does not exist,
    holds no run or whose runs did not log ``key`` (naming the keys they did log); the runs found."""
    root = Path(cfg.root)
    if not root.exists():
        raise ValueError(f"root={cfg.root!r} does not exist: give the folder of a train run, a multirun or a "
                         "compare/pipeline run")
    if not root.is_dir():
        raise ValueError(f"root={cfg.root!r} is a file, not a folder: give the folder that holds the runs")
    runs, skipped = find_runs(root)
    if not runs:
        other = f"; {len(skipped)} summary.json without a learning curve skipped (not train runs)" if skipped else ""
        raise ValueError(f"root={cfg.root!r} holds no run (no train run's summary.json below it, stale runs left "
                         f"out{other})")
    groups = sweep_groups(root, runs)
    curves = {label: [read_json(run / "summary.json")["curve"] for run in members] for label, members in groups.items()}
    logged = sorted({k for c in curves.values() for curve in c for point in curve for k in point} - set(NOT_METRICS))
    if cfg.key not in logged:
        raise ValueError(f"key={cfg.key!r} is invalid: no run below {cfg.root} logged it; valid: {', '.join(logged)}")
    return Sweep(groups, curves, skipped)


def run(cfg: PlotSweepConfig) -> Path:
    """Write ``<run_dir>/sweep.png`` (after :func:`validate`); says how many summaries without a curve it
    skipped."""
    from marl_vlcm.plots import plot_curves

    sweep = validate(cfg)
    if sweep.skipped:
        shown = ", ".join(str(p.relative_to(cfg.root)) for p in sweep.skipped[:5])
        more = f", ... ({len(sweep.skipped) - 5} more)" if len(sweep.skipped) > 5 else ""
        print(f"plot-sweep: skipped {len(sweep.skipped)} summary.json without a learning curve (not train runs): "
              f"{shown}{more}")
    runs = sum(len(r) for r in sweep.groups.values())
    path = plot_curves(dict(sorted(sweep.curves.items())), Path(cfg.run_dir) / "sweep.png",
                       title=f"{runs} runs under {cfg.root}", key=cfg.key)
    print(f"wrote {path}")
    return path


def register_configs() -> None:
    """Store :class:`PlotSweepConfig` as Hydra's ``plot-sweep`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="plot-sweep", node=PlotSweepConfig)
