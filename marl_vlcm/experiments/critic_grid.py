"""``marl-vlcm critic-grid``: pretrain and evaluate a grid of MA-VLCM variants (the paper's Table II).

Every variant is one ``marl-vlcm pretrain`` run with its own overrides (adapters, backbone, the no-GAT
ablation) on the same data and budget, then ``marl-vlcm evaluate-critic`` on the same ID and OOD test data, in
``<run_dir>/<variant>/``, run by the grid runner (:mod:`marl_vlcm.experiments.grid`: a finished variant whose
record, i.e. both jobs' resolved configs and data fingerprints, matches and whose code records show no changed
module is reused; a killed one resumes from its trainer state; any other is moved to ``<variant>.stale<k>``
and rerun; ``critic-grid.log`` says which). Outputs:
``table.md`` laid out like the paper's Table II (a block of metric rows per variant; columns: split x world
family), ``results.json`` and ``boxplots.png`` (Spearman and MSE of each variant over the worlds of all splits).
The default grid runs on a CPU; ``preset=grid-paper`` is the paper's (two backbone sizes, on a GPU).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm import configs
from marl_vlcm.experiments import grid
from marl_vlcm.experiments.stats import format_with_ci
from marl_vlcm.io import atomic_path
from marl_vlcm.jobs.train_config import LoggerConfig

METRICS = (("spearman", "Spearman rho"), ("mse", "MSE"), ("mae", "MAE"), ("bias", "bias (mean pred - truth)"),
           ("mpiw", "interval width (MPIW)"), ("picp", "coverage (PICP, 90% target)"))


@dataclass
class GridVariant:
    """One model variant: a name and its ``marl-vlcm pretrain`` overrides."""

    name: str = "tiny-lora"
    overrides: list[str] = field(default_factory=list)


def tiny_grid() -> list[GridVariant]:
    """The grid on this CPU: the tiny backbone frozen and with LoRA, and LoRA without the graph module."""
    return [GridVariant("tiny-frozen", ["model.adapters=none"]), GridVariant("tiny-lora", ["model.adapters=lora"]),
            GridVariant("tiny-lora-no-gat", ["model.adapters=lora", "model.graph=false"])]


@dataclass
class CriticGridConfig:
    """Attributes:
        variants: the model variants (names must differ).
        train / calibration: pretraining and conformal-calibration data (dataset or split directories).
        splits: split name -> test data directories, as ``evaluate-critic`` takes them.
        pretrain_overrides: overrides shared by every variant (budget, target, device, ...).
        clips: test clips per world.
        logger: the logger settings of every pretraining run (wandb off unless ``logger.wandb=true``).
        threads: OpenMP and torch threads of every job (``None``: their default).
        report_only: run nothing; tabulate the finished variants whose record matches.
    """

    variants: list[GridVariant] = field(default_factory=tiny_grid)
    train: list[str] = field(default_factory=lambda: ["runs/data/id-seed0"])
    calibration: list[str] = field(default_factory=list)
    splits: dict[str, list[str]] = field(default_factory=lambda: {"id": ["runs/data/id-seed1"],
                                                                  "ood": ["runs/data/ood-seed2"]})
    pretrain_overrides: list[str] = field(default_factory=list)
    clips: int = 100
    logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(wandb=False))
    threads: int | None = None
    report_only: bool = False
    run_dir: str = "runs/critic-grid"
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"preset": None}])


def validate(cfg: CriticGridConfig) -> None:
    """Fail before any run on variants without distinct names, data folders without a manifest, or a variant
    whose pretrain config the pretrain job refuses."""
    names = [v.name for v in cfg.variants]
    if len(set(names)) != len(names) or not names:
        raise ValueError(f"variants={names} is invalid: expected at least one variant, with distinct names")
    if cfg.threads is not None and cfg.threads <= 0:
        raise ValueError(f"threads={cfg.threads} is invalid; valid: a positive number (or null)")
    grid.data_fingerprint([*cfg.train, *cfg.calibration, *(d for dirs in cfg.splits.values() for d in dirs)])
    from marl_vlcm.jobs import pretrain

    for variant in cfg.variants:
        try:
            pretrain.validate(variant_configs(cfg, variant, Path(cfg.run_dir) / variant.name)[0])
        except Exception as error:  # Hydra's and the job's errors both name the bad value
            raise ValueError(f"variant {variant.name}: marl-vlcm pretrain refuses its config: {error}") from error


def variant_configs(cfg: CriticGridConfig, variant: GridVariant, out: Path) -> tuple[Any, dict[str, str], Any]:
    """A variant's resolved ``pretrain`` config and group choices (``pretrain_overrides`` then the variant's
    own, composed by Hydra, with the grid's data, logger and folder set on it), and its ``evaluate-critic``
    config."""
    from marl_vlcm.jobs.evaluate_critic import EvaluateCriticConfig

    pretrain, choices = configs.compose("pretrain", [*cfg.pretrain_overrides, *variant.overrides])
    pretrain = configs.merged(pretrain, {"data.train": list(cfg.train), "data.calibration": list(cfg.calibration),
                                         "run_dir": str(out), "threads": cfg.threads})
    pretrain = dataclasses.replace(pretrain, logger=dataclasses.replace(cfg.logger))
    evaluate = EvaluateCriticConfig(checkpoint=str(out / "checkpoint"), splits=dict(cfg.splits), clips=cfg.clips,
                                    run_dir=str(out / "evaluation"))
    return pretrain, choices, evaluate


def grid_runs(cfg: CriticGridConfig, root: Path) -> list[grid.GridRun]:
    """One run per variant: its pretraining (resumed from ``trainer_state.pt``) then its evaluation, each
    started from its resolved config; its record holds both configs and the fingerprints of every data folder
    they read (their code: the ``code.json`` each job writes, by the grid's reuse rule)."""
    data = grid.data_fingerprint([*cfg.train, *cfg.calibration, *(d for dirs in cfg.splits.values() for d in dirs)])
    runs = []
    for variant in cfg.variants:
        out = root / variant.name
        pretrain, choices, evaluate = variant_configs(cfg, variant, out)
        record = {"config": {"pretrain": configs.resolved(pretrain),
                             "evaluate-critic": configs.resolved(evaluate, (*configs.NOT_RESULTS, "checkpoint"))},
                  "data": data}
        runs.append(grid.GridRun(variant.name, out, [
            grid.Step.of("pretrain", pretrain, choices, out / "summary.json", out / "pretrain.log",
                         out / "trainer_state.pt"),
            grid.Step.of("evaluate-critic", evaluate, {}, out / "evaluation" / "evaluation.json",
                         out / "evaluate.log")], record))
    return runs


def run(cfg: CriticGridConfig) -> dict[str, Any]:
    from marl_vlcm.plots import plot_variant_boxes

    validate(cfg)
    root = Path(cfg.run_dir)
    runs = grid_runs(cfg, root)
    finished = grid.run_grid(runs, threads=cfg.threads, report_only=cfg.report_only, record_name="grid_run.json",
                             log=grid.file_logger(root / "critic-grid.log"), desc="critic-grid")
    results: dict[str, Any] = {}
    for variant in cfg.variants:
        if not finished[variant.name]:
            continue
        out = root / variant.name
        summary = grid.read_json(out / "summary.json")
        results[variant.name] = {"overrides": list(variant.overrides), "steps": summary["steps"],
                                 "train_s_per_step": summary["final"].get("time/s_per_step"),
                                 "evaluation": grid.read_json(out / "evaluation" / "evaluation.json")}
    if not results:
        raise SystemExit(f"report_only: no variant of this grid is finished yet in {root}")
    table = grid_table(results)
    with atomic_path(root / "table.md") as tmp:
        tmp.write_text(table + "\n")
    with atomic_path(root / "results.json") as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    plot_variant_boxes({name: r["evaluation"] for name, r in results.items()}, root / "boxplots.png")
    print(table)
    return results


def grid_table(results: dict[str, Any]) -> str:
    """Table II: per variant, training s/step and inference s/clip, then one row per metric with a column
    per (split, world family), each figure with its episode-bootstrap CI."""
    columns = sorted({(split, family) for r in results.values() for split, entry in r["evaluation"]["splits"].items()
                      for family in entry["families"]}, key=lambda c: (c[0] != "id", c))
    lines = ["| variant | metric | " + " | ".join(f"{s.upper()} {f}" for s, f in columns) + " |",
             "|---|---|" + "---|" * len(columns)]
    for name, r in results.items():
        splits = r["evaluation"]["splits"]
        s_per_clip = sum(e["s_per_clip"] for e in splits.values()) / len(splits)
        lines.append(f"| **{name}** | train s/step, inference s/clip | "
                     f"{r['train_s_per_step'] or float('nan'):.3f} s/step "
                     f"({r['steps']} steps), {s_per_clip:.4f} s/clip |" + " |" * (len(columns) - 1))
        for key, label in METRICS:
            cells = [splits.get(s, {}).get("families", {}).get(f, {}) for s, f in columns]
            lines.append(f"| | {label} | "
                         + " | ".join(format_with_ci(m.get(key, float("nan")), m.get("ci", {}).get(key))
                                      for m in cells) + " |")
    return "\n".join(lines)


def register_configs() -> None:
    """Store :class:`CriticGridConfig` as Hydra's ``critic-grid`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="critic-grid", node=CriticGridConfig)
