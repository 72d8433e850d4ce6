"""``marl-vlcm pipeline``: the main job, end to end on the embedded defaults (tiny backbone, CPU).

Stages, each a ``marl-vlcm`` job of its own (run one alone with the command the pipeline prints):

1. ``collect``: a small multi-level dataset of the ID split (train, conformal calibration and test seeds)
   and of the OOD split (test);
2. ``pretrain``: the tiny MA-VLCM on the ID training data (causal clips, previous actions);
3. ``evaluate-critic``: value estimation ID and OOD, in the paper's Table II layout;
4. ``compare``: MAPPO with the learned critic and with the frozen VLCM critic;
5. ``report.md`` and ``report.html`` (plots embedded): everything above, in ``run_dir``, with the stage
   timings of ``timings.json``.

Finished stages are skipped on a rerun (each stage resumes or reuses its outputs: ``compare`` by the grid
runner's reuse rule, :mod:`marl_vlcm.experiments.grid`). Every stage is a subprocess run by
:func:`marl_vlcm.experiments.grid.run_job` from its resolved config, written once to its folder's
``config.yaml`` (:mod:`marl_vlcm.configs`); its output shows and goes to ``<run_dir>/pipeline.log``.
``timings.json`` holds the seconds of each stage's last run: a run of some stages (``stages=[report]``)
replaces their rows and keeps the others'.
"""

from __future__ import annotations

import dataclasses
import json
import re
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm import configs
from marl_vlcm.critics.vlcm.pretrain import VlcmDataConfig, VlcmPretrainConfig
from marl_vlcm.data import ClipConfig
from marl_vlcm.experiments import grid
from marl_vlcm.experiments.compare.config import CompareConfig, CompareEnv, CompareTask
from marl_vlcm.io import atomic_path
from marl_vlcm.jobs.train_config import LoggerConfig
from marl_vlcm.validation import check_multiple

STAGES = ("collect", "pretrain", "evaluate", "compare", "report")


def pretrain_defaults() -> VlcmPretrainConfig:
    """The pretrain stage: 150 steps of the tiny MA-VLCM on 16-step causal clips (previous actions), 16 per
    episode; its data, calibration data and ``run_dir`` are the pipeline's own."""
    clip = ClipConfig(horizon=16, convention="causal", actions="previous", clips_per_episode=16,
                      seed="${pretrain.seed}")
    return VlcmPretrainConfig(steps=150, data=VlcmDataConfig(clip=clip), logger=LoggerConfig(wandb=False),
                              run_dir="${run_dir}/pretrain")


def compare_defaults() -> CompareConfig:
    """The compare stage: MAPPO with the learned critic and with the frozen VLCM, one seed, smoke-scale
    budgets; its statistics read the training curve (no evaluation episodes) with the same verdict logic.
    Its ``checkpoint`` and ``run_dir`` are the pipeline's own."""
    tasks = [CompareTask("rware-tiny-2ag", "rware-tiny-2ag", "id"),
             CompareTask("offroad-3ag-t0", "offroad-3ag", "id", {"terrain_seed": 0})]
    return CompareConfig(tasks=tasks, critics=["mlp", "vlcm-frozen"], seeds=[0], total_frames=24_000,
                         frames_per_batch=2_400, env=CompareEnv(num_envs=12, max_steps=100),
                         metric="train/team_return", eval_episodes=0, final_points=3, reference_episodes=5,
                         run_dir="${run_dir}/compare")


@dataclass
class PipelineConfig:
    """Attributes:
        stages: which stages to run, in order (default: all).
        episodes / test_episodes: episodes per world of the training and of each test/calibration set.
        max_steps: episode cap of every collected world.
        id_split / ood_split: the split presets (``marl_vlcm/conf/split``) to collect.
        levels: policy levels of the collection (``None``: collect's defaults), as ``{name, kind, ...}``.
        pretrain: the ``marl-vlcm pretrain`` config of the pretrain stage, under its own names
            (``pretrain.steps``, ``pretrain.data.clip.horizon``); its data and ``run_dir`` are set here.
        clips: test clips per world of the evaluate stage.
        compare: the ``marl-vlcm compare`` config of the compare stage, under its own names
            (``compare.total_frames``, ``compare.env.num_envs``, ``compare.critics``, ``compare.seeds``: one
            seed gives no who-won verdict but "no critic learned"; a winner needs a CI, so at least 3 seeds);
            its ``checkpoint`` and ``run_dir`` are set here. Each of its runs is a ``marl-vlcm train`` whose
            config is built from these fields (:func:`marl_vlcm.experiments.compare.config.train_config`).
    """

    run_dir: str = "runs/pipeline"
    stages: list[str] = field(default_factory=lambda: list(STAGES))
    episodes: int = 10
    test_episodes: int = 5
    max_steps: int = 100
    id_split: str = "id"
    ood_split: str = "ood"
    levels: list[dict[str, Any]] | None = None
    pretrain: VlcmPretrainConfig = field(default_factory=pretrain_defaults)
    clips: int = 50
    compare: CompareConfig = field(default_factory=compare_defaults)


def marl_vlcm(log: Path, job: str, *args: str) -> None:
    """Run one ``marl-vlcm`` job as a subprocess (its progress bar shows, its output also goes to ``log``);
    fail loudly."""
    print(f"\n$ marl-vlcm {job} {' '.join(args)}", flush=True)
    try:
        grid.run_job(job, list(args), log, echo=True)
    except RuntimeError as error:
        raise RuntimeError(f"stage failed: {error}") from error


def start(log: Path, job: str, config: Any, choices: dict[str, str], *extra: str) -> None:
    """Run ``marl-vlcm <job>`` from ``config`` (its resolved config, a dataclass): written once to
    ``<config.run_dir>/config.yaml``, which the job starts from (:mod:`marl_vlcm.configs`)."""
    path = configs.write(Path(config.run_dir) / f"{configs.CONFIG_NAME}.yaml", job, config, choices)
    marl_vlcm(log, job, *configs.start_flags(path), *extra)


def validate(cfg: PipelineConfig) -> None:
    """Fail before any stage on an unknown stage or a MAPPO budget that the compare stage's runs would cut."""
    unknown = [s for s in cfg.stages if s not in STAGES]
    if unknown:
        raise ValueError(f"stages {unknown} are invalid; valid: {', '.join(STAGES)}")
    compare = cfg.compare
    if compare.frames_per_batch and compare.env.num_envs:
        check_multiple("compare.frames_per_batch", compare.frames_per_batch, "compare.env.num_envs",
                       compare.env.num_envs)
    if compare.total_frames and compare.frames_per_batch:
        check_multiple("compare.total_frames", compare.total_frames, "compare.frames_per_batch",
                       compare.frames_per_batch)


# the collected sets: name -> (the pipeline's split setting, collection seed, its episodes setting)
SETS = {"train": ("id_split", 0, "episodes"), "calib": ("id_split", 3, "test_episodes"),
        "test": ("id_split", 1, "test_episodes"), "ood": ("ood_split", 2, "test_episodes")}


def collect_configs(cfg: PipelineConfig, root: Path) -> dict[str, tuple[Any, dict[str, str]]]:
    """Each set's ``collect`` config and group choices: its split preset, then its seed, episodes, episode cap,
    levels and folder."""
    out = {}
    for name, (split, seed, episodes) in SETS.items():
        node, choices = configs.compose("collect", [f"split={getattr(cfg, split)}"])
        folder = str(root / "data" / name)
        settings = {"seed": seed, "episodes": getattr(cfg, episodes), "max_steps": cfg.max_steps,
                    "out_dir": folder, "run_dir": folder, **({"levels": cfg.levels} if cfg.levels else {})}
        out[name] = (configs.merged(node, settings), choices)
    return out


def stage_configs(cfg: PipelineConfig, root: Path) -> dict[str, Any]:
    """The pretrain, evaluate and compare stages' configs: the pipeline's, with the folders and checkpoint it
    sets."""
    from marl_vlcm.jobs.evaluate_critic import EvaluateCriticConfig

    data, resume = root / "data", (root / "pretrain" / "trainer_state.pt").is_file()
    checkpoint = str(root / "pretrain" / "checkpoint")
    pretrain = dataclasses.replace(cfg.pretrain, run_dir=str(root / "pretrain"), resume=resume,
                                   data=dataclasses.replace(cfg.pretrain.data, train=[str(data / "train")],
                                                            calibration=[str(data / "calib")]))
    evaluate = EvaluateCriticConfig(checkpoint=checkpoint, clips=cfg.clips, run_dir=str(root / "evaluation"),
                                    splits={"id": [str(data / "test")], "ood": [str(data / "ood")]})
    compare = dataclasses.replace(cfg.compare, checkpoint=checkpoint, run_dir=str(root / "compare"))
    return {"pretrain": pretrain, "evaluate": evaluate, "compare": compare}


def run(cfg: PipelineConfig) -> dict[str, Any]:
    from marl_vlcm.jobs import collect

    validate(cfg)
    root = Path(cfg.run_dir).resolve()
    if "collect" in cfg.stages:  # every collection checked before the first stage
        for name, (config, _) in collect_configs(cfg, root).items():
            try:
                collect.validate(config)
            except ValueError as error:
                raise ValueError(f"the {name} set: marl-vlcm collect refuses its config: {error}") from error
    root.mkdir(parents=True, exist_ok=True)
    log = root / "pipeline.log"
    timings = read_timings(root)
    for stage in cfg.stages:
        begun = time.perf_counter()
        print(f"\n=== stage {STAGES.index(stage) + 1}/{len(STAGES)}: {stage} ===", flush=True)
        if stage == "collect":
            for config, choices in collect_configs(cfg, root).values():
                start(log, "collect", config, choices)
        elif stage == "pretrain":
            start(log, "pretrain", stage_configs(cfg, root)["pretrain"], {"critic": "vlcm"})
        elif stage == "evaluate":
            start(log, "evaluate-critic", stage_configs(cfg, root)["evaluate"], {})
        elif stage == "compare":
            start(log, "compare", stage_configs(cfg, root)["compare"], {})
        elif stage == "report":
            write_report(root)  # reads the timings.json written after each stage before it
        timings[stage] = time.perf_counter() - begun
        write_timings(root, timings)
        print(f"=== {stage} done in {timings[stage]:.0f} s ===", flush=True)
    return timings


def read_timings(root: Path) -> dict[str, float]:
    """The stage timings of ``<root>/timings.json`` (``{}`` without one), which this run's stages update."""
    from marl_vlcm.io import read_json

    path = root / "timings.json"
    if not path.is_file():
        return {}
    timings = read_json(path)
    if not isinstance(timings, dict):
        raise ValueError(f"{path} is not a {{stage: seconds}} object: the file was edited; remove it to start "
                         "the timings afresh")
    return timings


def write_timings(root: Path, timings: dict[str, float]) -> None:
    """``<root>/timings.json``, in the order of :data:`STAGES` (then any other row), written atomically."""
    ordered = {s: timings[s] for s in STAGES if s in timings} | timings
    with atomic_path(root / "timings.json") as tmp:
        tmp.write_text(json.dumps(ordered, indent=1))


def dataset_table(root: Path) -> list[str]:
    """The dataset section: one row per collected set and world, one column per policy level (mean ± std of
    the team return), and the episodes counted."""
    manifests = [(m.parent.parent.name, m.parent.name, json.loads(m.read_text()))
                 for m in sorted((root / "data").glob("*/*/manifest.json"))]
    if not manifests:
        return ["(not run)"]
    levels = list(dict.fromkeys(lv["name"] for *_, m in manifests for lv in m["levels"]))
    lines = ["| set | world | episodes | " + " | ".join(levels) + " |", "|---|---|---|" + "---|" * len(levels)]
    for name, world, manifest in manifests:
        cells = {lv["name"]: f"{lv['mean']:.2f} ± {lv['std']:.2f}" for lv in manifest["levels"]}
        episodes = sum(lv["episodes"] for lv in manifest["levels"])
        lines.append(f"| {name} | {world} | {episodes} | " + " | ".join(cells.get(lv, "") for lv in levels) + " |")
    return lines


def write_report(root: Path) -> Path:
    """``report.md`` and ``report.html`` (plots embedded): the dataset, the critic's Table II and the MAPPO
    comparison, with their plots."""
    from marl_vlcm.experiments.report import write_reports

    lines = ["# marl-vlcm pipeline report", "", "## 1. Dataset", "",
             "Team return per policy level (mean ± std over episodes) of each collected set and world.", ""]
    lines += dataset_table(root)
    spectra = sorted((root / "data").glob("train/*/return_spectrum.png"))
    lines += [""] + [f"![return spectrum {p.parent.name}]({p.relative_to(root).as_posix()})" + "\n" for p in spectra]
    lines += ["## 2. MA-VLCM value estimation", ""]
    table = root / "evaluation" / "table.md"
    lines += [table.read_text() if table.exists() else "(not run)", ""]
    for plot, alt in (("evaluation/values.png", "predicted against true returns"), ("pretrain/losses.png", "losses")):
        if (root / plot).exists():
            lines += [f"![{alt}]({plot})", ""]
    lines += ["## 3. MAPPO with each critic", ""]
    compare = root / "compare" / "report.md"
    if compare.exists():
        text = compare.read_text().replace("# Critic comparison", "").replace("## ", "### ").strip()
        lines += [re.sub(r"!\[([^\]]*)\]\(([^)]+)\)", r"![\1](compare/\2)", text)]
    else:
        lines += ["(not run)"]
    timings = root / "timings.json"
    if timings.exists():
        lines += ["", "## Stage timings", "", "Seconds of each stage's last run, as `timings.json` held them when "
                  "this report was written.", "", "| stage | seconds |", "|---|---|"]
        lines += [f"| {stage} | {seconds:.0f} |" for stage, seconds in json.loads(timings.read_text()).items()]
    path, page = write_reports(root, "\n".join(lines) + "\n", "marl-vlcm pipeline report")
    print(f"report: {path} and {page}")
    return path


def register_configs() -> None:
    """Store :class:`PipelineConfig` as Hydra's ``pipeline`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="pipeline", node=PipelineConfig)
