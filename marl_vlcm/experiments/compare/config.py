"""The configuration of ``marl-vlcm compare``: its tasks, critics and budgets, the resolved ``marl-vlcm train``
config of each run (:func:`train_config`), and the checks of every setting before any run."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm.jobs.train_config import LoggerConfig, TrainConfig
from marl_vlcm.precision import resolve_precision


@dataclass(frozen=True)
class CompareCritic:
    """A critic of the comparison: the train job's ``critic`` option, the train settings it adds
    (``{dotted key: value}``) and the compare setting naming the checkpoint it loads (``None``: none)."""

    option: str
    settings: Mapping[str, Any] = field(default_factory=dict)
    checkpoint: str | None = None


# Every critic but ``mlp`` (MAPPO's standard critic, as MAPPO runs it: global state, PopArt value
# normalisation) predicts returns on their own scale (``algorithm.value_norm=false``), so that each matched pair
# differs in one thing: pretraining (mlp-obs / mlp-pretrained), the representation frozen (mlp-pretrained-frozen
# / vlcm-frozen) or tuned (mlp-pretrained / vlcm-head, vlcm-lora)
UNNORMALISED = {"algorithm.value_norm": False}
CRITICS: dict[str, CompareCritic] = {
    "mlp": CompareCritic("mlp"),
    # mlp-pretrained's architecture and inputs (observations and steps left) from scratch
    "mlp-obs": CompareCritic("mlp", {"critic.inputs": "observations", **UNNORMALISED}),
    "mlp-pretrained": CompareCritic("mlp", UNNORMALISED, "mlp_checkpoint"),
    "mlp-pretrained-frozen": CompareCritic("mlp", {"critic.mode": "frozen", **UNNORMALISED}, "mlp_checkpoint"),
    "vlcm-frozen": CompareCritic("vlcm", {"critic.mode": "frozen", **UNNORMALISED}, "checkpoint"),
    "vlcm-head": CompareCritic("vlcm", {"critic.mode": "head", **UNNORMALISED}, "checkpoint"),
    # adapters in the top LM layer (benchmarks/README.md: the MAPPO iteration by critic mode)
    "vlcm-lora": CompareCritic("vlcm", {"critic.mode": "lora", "critic.lora_layers": 1, **UNNORMALISED},
                               "checkpoint"),
}
# critic -> the job setting naming the checkpoint it loads
CHECKPOINT_OF = {name: c.checkpoint for name, c in CRITICS.items() if c.checkpoint}
BASELINE = "mlp"
# the contrasts the report states, each the paired difference a - b over seeds (all Holm-corrected together):
# what pretraining adds, what the vision-language representation adds frozen and tuned, and the standard
# MAPPO critic against the best of the others ("best": chosen per task after the runs)
CONTRASTS = (("pretraining", "mlp-pretrained", "mlp-obs"),
             ("representation, frozen", "vlcm-frozen", "mlp-pretrained-frozen"),
             ("representation, tuned (head)", "vlcm-head", "mlp-pretrained"),
             ("representation, tuned (LoRA)", "vlcm-lora", "mlp-pretrained"),
             ("best against mlp", "best", "mlp"))
# the split labels of a task: in the training distribution of the pretrained critics, or out of it
SPLITS = ("id", "ood")
METRICS = ("eval/team_return", "train/team_return")
SAMPLED = "eval_sampled/team_return"  # reported beside the deterministic return, read by no statistic
VALUE_KEYS = {"train/value_ev_mc": "explained variance (MC)", "train/value_spearman_mc": "Spearman (MC)"}


@dataclass
class CompareTask:
    """One task. ``split``: ``id`` or ``ood``; ``preset``: the ``marl_vlcm/conf/preset`` file whose settings
    every run gets; ``total_frames`` / ``seeds``: its budget (``None``: the job's ``budgets[<family>]`` /
    ``seeds``); ``critics``: the job's critics it runs (``None``: all of them); ``checkpoints`` /
    ``mlp_checkpoints``: the pretrained critics this task loads instead of the job's (``None``: the job's),
    e.g. a language task's critics pretrained on ``id-lang``, whose prompts state the constraints
    (``tasks.3.checkpoints=[...]``)."""

    name: str = "rware-tiny-2ag"
    env: str = "rware-tiny-2ag"
    split: str = "id"
    overrides: dict[str, Any] = field(default_factory=dict)
    preset: str | None = None
    total_frames: int | None = None
    seeds: list[int] | None = None
    critics: list[str] | None = None
    checkpoints: list[str] | None = None
    mlp_checkpoints: list[str] | None = None


def default_tasks() -> list[CompareTask]:
    """The protocol's tasks, with the planner hint off for the actor and every critic (its cost-to-go would
    hand every critic the return): Offroad terrain 0 (ID), terrain 7 and the 5-robot team on it (OOD), two
    language tasks of the constraint family on terrain 7 (``keep_out_north``, seen in pretraining, and
    ``keep_out_west``, held out of it; stated in the prompt only); RWARE ``tiny-2ag`` (ID) and ``tiny-4ag``
    (OOD) with the MLP critics and the head-tuned VLCM."""
    offroad, rware = [0, 1, 2, 3, 4], [0, 1, 2]
    unhinted = {"planner_hint": False}

    def terrain(seed: int, **more: Any) -> dict[str, Any]:
        return {"terrain_seed": seed, **unhinted, **more}

    return [CompareTask("offroad-3ag-t0", "offroad-3ag", "id", terrain(0), "offroad", seeds=offroad),
            CompareTask("offroad-3ag-t7", "offroad-3ag", "ood", terrain(7), "offroad", seeds=offroad),
            CompareTask("offroad-5ag-t7", "offroad-5ag", "ood", terrain(7), "offroad", seeds=offroad),
            CompareTask("offroad-3ag-t7-keep-out-north", "offroad-3ag", "ood",
                        terrain(7, constraint="keep_out_north"), "offroad", seeds=offroad),
            CompareTask("offroad-3ag-t7-keep-out-west", "offroad-3ag", "ood",
                        terrain(7, constraint="keep_out_west"), "offroad", seeds=offroad),
            CompareTask("rware-tiny-2ag", "rware-tiny-2ag", "id", {}, "rware", seeds=rware,
                        critics=list(RWARE_CRITICS)),
            CompareTask("rware-tiny-4ag", "rware-tiny-4ag", "ood", {}, "rware", seeds=rware,
                        critics=list(RWARE_CRITICS))]


# RWARE's cells: the MLP critics and the head-tuned VLCM (the best other VLCM mode joins once the Offroad
# cells name it)
RWARE_CRITICS = ["mlp", "mlp-pretrained", "vlcm-head"]


def task_critics(cfg: "CompareConfig", task: CompareTask) -> list[str]:
    """The critics ``task`` runs: the job's, less those its own ``critics`` leaves out."""
    return [c for c in cfg.critics if task.critics is None or c in task.critics]


@dataclass
class CompareEnv:
    """The train job's ``env.num_envs`` and ``env.max_steps`` of every run (``None``: the task preset's)."""

    num_envs: int | None = None
    max_steps: int | None = None


@dataclass
class CompareConfig:
    """Attributes:
        checkpoint: the pretrained MA-VLCM (``<pretrain run_dir>/checkpoint``) of the ``vlcm-*`` critics.
        mlp_checkpoint: the ``marl-vlcm pretrain-mlp`` checkpoint of ``mlp-pretrained(-frozen)``.
        checkpoints / mlp_checkpoints: instead, one checkpoint per pretraining seed: MAPPO seed ``k`` uses
            entry ``k mod len`` (3 pretraining seeds under 5 MAPPO seeds: 0, 1, 2, 0, 1), so the seed-to-seed
            spread includes the pretraining's. ``results.json`` records each one's steps and seed.
        tasks: tasks to train on; critics: keys of ``CRITICS`` (all of them by default: the contrasts of
            ``CONTRASTS`` need every one).
        seeds: training seeds of every task (``None``: each task's own).
        budgets: frames per run by world family, for tasks without their own ``total_frames``.
        total_frames / frames_per_batch / env.num_envs / env.max_steps: the train settings of these names,
            set for every run when not ``None`` (smoke tests and the pipeline); ``None`` keeps the task preset's.
        metric: the curve every statistic reads: ``eval/team_return`` (the deterministic policy on
            ``eval_episodes`` full episodes, ``eval_points`` times per run) or ``train/team_return``.
        final_points: the final return is the mean of a run's last ``final_points`` curve points.
        reference_episodes: episodes of the zero-noise expert and of the random policy per task (the
            normalisation: 0 random, 1 expert; the threshold of "frames to 90% of the expert").
        learn_margin: a critic learned on a task when the 95% CI of its final return lies above the random
            policy's return + ``learn_margin`` x (expert - random).
        bootstrap_resamples: bootstrap resamples of every CI.
        train_overrides: more ``marl-vlcm train`` settings for every run (``key=value``, merged last).
        logger: the logger settings of every run (wandb off unless ``logger.wandb=true``).
        parallel: processes at a time (each a ``marl-vlcm train`` subprocess; give each a core).
        seeds_per_process: up to this many seeds of one task and critic train in one process
            (``train seeds=[...]``: stacked where they stack, else one after another), each decided, reused
            and resumed as its own run.
        threads: torch and OpenMP threads of every process (``None``: torch's default); not part of a run's
            record, nor are ``parallel``, ``seeds_per_process`` and the launcher, so a grid can be continued
            with others.
        launcher: where the processes run: ``local`` (subprocesses), ``submitit`` (Slurm jobs, or local ones with
            ``launcher_options={cluster: local}``; ``marl-vlcm[sweeps]``) or ``ray`` (tasks on a Ray cluster,
            ``launcher_options={address: auto}``; ``marl-vlcm[distributed]``): :mod:`marl_vlcm.experiments.launchers`.
        launcher_options: the launcher's settings (submitit: ``cluster``, ``folder`` and its executor's
            parameters such as ``timeout_min``, ``slurm_partition``, ``cpus_per_task``; ray: ``address``,
            ``cpus_per_task`` and, for a local instance, ``ray.init`` settings such as ``num_cpus``).
        replay: ``false`` (the default): a finished run made by other code (a module it imported changed) is rerun.
            ``true``: it is replayed up to its first evaluation and reused when this code reproduces every
            metric the statistics read there; an edit whose effect begins later passes that check, so use
            it only for edits known to leave later iterations alone (e.g. logging).
        report_only: run nothing; report the finished runs that match their record and list the others (a
            partial grid, e.g. between sittings).
    """

    checkpoint: str | None = None
    mlp_checkpoint: str | None = None
    checkpoints: list[str] = field(default_factory=list)
    mlp_checkpoints: list[str] = field(default_factory=list)
    tasks: list[CompareTask] = field(default_factory=default_tasks)
    critics: list[str] = field(default_factory=lambda: list(CRITICS))
    seeds: list[int] | None = None
    # Offroad: 64 batches of 19,200 (hint off, MAPPO from scratch is still climbing at 614k frames); RWARE: 312
    # batches of 16,000 (preset=rware)
    budgets: dict[str, int] = field(default_factory=lambda: {"offroad": 1_228_800, "rware": 4_992_000})
    total_frames: int | None = None
    frames_per_batch: int | None = None
    env: CompareEnv = field(default_factory=lambda: CompareEnv())
    metric: str = "eval/team_return"
    eval_points: int = 16
    eval_episodes: int = 16
    final_points: int = 1
    reference_episodes: int = 16
    learn_margin: float = 0.05
    bootstrap_resamples: int = 2000
    train_overrides: list[str] = field(default_factory=list)
    logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(wandb=False))
    parallel: int = 1
    seeds_per_process: int = 1
    threads: int | None = None
    launcher: str = "local"
    launcher_options: dict[str, Any] = field(default_factory=dict)
    replay: bool = False
    report_only: bool = False
    run_dir: str = "runs/compare"
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"preset": None}])


def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parents[2] / "conf" / "preset" / f"{name}.yaml"


def frames(cfg: CompareConfig, task: CompareTask) -> int:
    """The frame budget of every run of ``task``."""
    from marl_vlcm.envs.info import world_family

    budget = cfg.total_frames or task.total_frames or cfg.budgets.get(world_family(task.env))
    if not budget:
        raise ValueError(f"task {task.name}: no frame budget (set the task's total_frames, total_frames= or "
                         f"budgets.{world_family(task.env)}=)")
    return int(budget)


def task_seeds(cfg: CompareConfig, task: CompareTask) -> list[int]:
    return list(cfg.seeds if cfg.seeds is not None else task.seeds if task.seeds is not None else [0, 1, 2])


def checkpoint_list(cfg: CompareConfig, setting: str, task: CompareTask | None = None) -> list[str]:
    """The checkpoints of ``setting`` (``checkpoint`` or ``mlp_checkpoint``) that ``task`` loads, one per
    pretraining seed: the task's own list, else the job's list, else the job's single one."""
    own = getattr(task, f"{setting}s") if task is not None else None
    if own:
        return list(own)
    single = getattr(cfg, setting)
    return list(getattr(cfg, f"{setting}s")) or ([single] if single else [])


def checkpoint_for(cfg: CompareConfig, setting: str, seed: int, task: CompareTask | None = None) -> str | None:
    """The checkpoint of ``setting`` that MAPPO seed ``seed`` of ``task`` loads: entry ``seed mod len`` of
    :func:`checkpoint_list`."""
    several = checkpoint_list(cfg, setting, task)
    return several[seed % len(several)] if several else None


def train_config(cfg: CompareConfig, task: CompareTask, critic: str, seed: int,
                 run_dir: Path) -> tuple[TrainConfig, dict[str, str]]:
    """The resolved ``marl-vlcm train`` config of one run and its group choices, from one composed base
    (``env=<task.env> critic=<option>``) by merges against the train schema, in this order: the task's preset
    (its ``critic.*`` keys for the MLP critics only), the job's budget, evaluation and logger, the critic's
    own settings and checkpoint, the task's world overrides, then ``train_overrides``."""
    from omegaconf import OmegaConf

    from marl_vlcm import configs

    if critic not in CRITICS:
        raise ValueError(f"critic {critic!r} is invalid; valid: {', '.join(CRITICS)}")
    own = CRITICS[critic]
    node, choices = configs.compose("train", [f"env={task.env}", f"critic={own.option}"])
    if task.preset is not None:
        preset = OmegaConf.load(preset_path(task.preset))
        if own.option != "mlp":
            preset.pop("critic", None)
        node = OmegaConf.merge(node, preset)
    total = frames(cfg, task)
    settings: dict[str, Any] = {"seed": seed, "run_dir": str(run_dir), "total_frames": total,
                                "frames_per_batch": cfg.frames_per_batch, "env.num_envs": cfg.env.num_envs,
                                "env.max_steps": cfg.env.max_steps, "threads": cfg.threads}
    settings = {k: v for k, v in settings.items() if v is not None}
    batch = int(settings.get("frames_per_batch", node.frames_per_batch))
    if cfg.eval_episodes > 0:  # the sampled policy's return is reported beside the deterministic one
        settings.update({"eval.every_frames": eval_every_frames(task.name, total, batch, cfg.eval_points),
                         "eval.episodes": cfg.eval_episodes, "eval.video": False, "eval.sampled": True})
    else:
        settings["eval.episodes"] = 0
    if own.checkpoint:
        settings["critic.checkpoint"] = checkpoint_for(cfg, own.checkpoint, seed, task)
    settings.update(own.settings)
    settings.update({f"env.overrides.{k}": v for k, v in task.overrides.items()})
    settings.update(configs.dotlist(cfg.train_overrides, "train_overrides"))
    node.logger = OmegaConf.structured(cfg.logger)
    return configs.merged(node, settings), choices


# compare's checkpoint settings -> the job that writes the checkpoint each takes
MADE_BY = {"checkpoint": "pretrain", "mlp_checkpoint": "pretrain-mlp"}


def checkpoint_kind(path: str) -> str | None:
    """The job that wrote the checkpoint folder ``path``: ``pretrain`` (an MA-VLCM card) or ``pretrain-mlp``
    (an MLP's architecture and training record); ``None`` for anything else (a hub id, a missing folder: the
    train job's own checks name it)."""
    from marl_vlcm.critics.checkpoint import FORMAT
    from marl_vlcm.io import read_json

    config = Path(path) / "config.json"
    if not config.is_file():
        return None
    card = read_json(config)
    if not isinstance(card, dict):
        return None
    if card.get("format") == FORMAT:
        return "pretrain"
    return "pretrain-mlp" if {"inputs", "hidden", "training"} <= set(card) else None


def check_checkpoint_kinds(cfg: "CompareConfig") -> None:
    """Each checkpoint given to ``checkpoint(s)`` is an MA-VLCM one and each given to ``mlp_checkpoint(s)`` a
    pretrain-mlp one (the job's and every task's), so that two swapped settings are named as compare's own,
    not as the ``critic.checkpoint`` of a train run."""
    for setting, made_by in MADE_BY.items():
        other = next(s for s in MADE_BY if s != setting)
        given = [(setting, cfg.checkpoint if setting == "checkpoint" else cfg.mlp_checkpoint)]
        given += [(f"{setting}s[{i}]", p) for i, p in enumerate(getattr(cfg, f"{setting}s"))]
        given += [(f"task {t.name}: {setting}s[{i}]", p) for t in cfg.tasks
                  for i, p in enumerate(getattr(t, f"{setting}s") or [])]
        for key, path in given:
            kind = checkpoint_kind(path) if path else None
            if kind is not None and kind != made_by:
                raise ValueError(f"{key}={path} is a `marl-vlcm {kind}` checkpoint, but {setting} takes a "
                                 f"`marl-vlcm {made_by}` one: give it as {other}= (or {other}s=) and the "
                                 f"`marl-vlcm {made_by}` checkpoint as {setting}= (checkpoint: the vlcm-* critics' "
                                 "MA-VLCM; mlp_checkpoint: the mlp-pretrained critics' MLP)")


def evaluations(total: int, batch: int, every_batches: int) -> int:
    """How many evaluations a run of ``total`` frames makes, evaluating every ``every_batches`` batches of
    ``batch`` frames and at its end (``marl-vlcm train``'s ``eval.every_frames``)."""
    batches = total // batch
    return batches // every_batches + (1 if batches % every_batches else 0)


def eval_every_frames(task: str, total: int, batch: int, points: int) -> int:
    """``eval.every_frames`` that gives a run of ``task`` exactly ``points`` evaluations; a ``ValueError``
    names the nearest ``eval_points`` that can be met where ``points`` cannot (evaluations fall on batch
    ends, so the report's "``points`` times per run" would otherwise not hold)."""
    batches = total // batch
    if batches < 1 or total % batch:  # a budget train refuses, naming the nearest valid ones
        return batch

    def every(p: int) -> int:
        return max(1, round(batches / p))

    if evaluations(total, batch, every(points)) == points:
        return every(points) * batch
    valid = {evaluations(total, batch, every(p)) for p in range(1, batches + 1)}
    valid = {p for p in valid if evaluations(total, batch, every(p)) == p}
    nearest = sorted(sorted(valid, key=lambda p: (abs(p - points), p))[:2])
    raise ValueError(f"eval_points={points} is invalid for task {task}: its {batches} batches of {batch} frames "
                     f"cannot hold {points} evaluations at batch ends (every {every(points)} batches gives "
                     f"{evaluations(total, batch, every(points))}); nearest valid: {' or '.join(map(str, nearest))}")


def _positive(name: str, value: int | None) -> None:
    if value is not None and (isinstance(value, bool) or not isinstance(value, int) or value <= 0):
        raise ValueError(f"{name}={value!r} is invalid; valid: a positive integer (or null for the task's own)")


def validate(cfg: CompareConfig) -> None:
    """Fail before any run on a bad critic, a missing checkpoint or one of the other kind (``checkpoint`` and
    ``mlp_checkpoint`` swapped), a bad metric, split, seed or count, or a task whose budget is unknown. The
    train config of every run is checked by the train job's own validation too (``compare.validate``, at
    the start of ``run``)."""
    _check_critics(cfg)
    _check_counts(cfg)
    if not cfg.tasks:
        raise ValueError("tasks=[] is invalid; valid: one or more tasks")
    for task in cfg.tasks:
        _check_task(cfg, task)
    names = [t.name for t in cfg.tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique: {names}")
    from marl_vlcm import configs

    child = configs.dotlist(cfg.train_overrides, "train_overrides")
    # the runs' precision, checked once here: a warning where bf16 would be emulated, auto resolved
    resolve_precision(child.get("precision", TrainConfig.precision), child.get("device", TrainConfig.device))


def _check_critics(cfg: CompareConfig) -> None:
    """Known critics, each with the pretrained checkpoints it loads, of the right kind."""
    bad = [c for c in cfg.critics if c not in CRITICS]
    if bad:
        raise ValueError(f"critics {bad} are invalid; valid: {', '.join(CRITICS)}")
    for task in cfg.tasks:
        bad = [c for c in task.critics or [] if c not in CRITICS]
        if bad:
            raise ValueError(f"task {task.name}: critics {bad} are invalid; valid: {', '.join(CRITICS)}")
    if not cfg.critics:
        raise ValueError(f"critics=[] is invalid; valid: one or more of {', '.join(CRITICS)}")
    check_checkpoint_kinds(cfg)
    for critic in cfg.critics:
        setting = CHECKPOINT_OF.get(critic)
        if setting and getattr(cfg, setting) and getattr(cfg, f"{setting}s"):
            raise ValueError(f"{setting}= and {setting}s= are both set; valid: one of them (a list gives MAPPO seed "
                             f"k the entry k mod its length)")
        for task in (t for t in cfg.tasks if setting and critic in task_critics(cfg, t)):
            if not checkpoint_list(cfg, setting, task):
                made_by = "marl-vlcm pretrain-mlp" if setting == "mlp_checkpoint" else "marl-vlcm pretrain"
                raise ValueError(f"critic {critic} needs {setting}=<{made_by} run_dir>/checkpoint (or the task's "
                                 f"own {setting}s; task {task.name} has neither; without it the critic would be "
                                 "untrained)")


def _check_counts(cfg: CompareConfig) -> None:
    """The metric, the launcher, and every count, budget and share in its range."""
    from marl_vlcm.experiments.launchers import check_launcher

    check_launcher(cfg.launcher, dict(cfg.launcher_options))
    if cfg.parallel < 1:
        raise ValueError(f"parallel={cfg.parallel} is invalid; valid: a positive number of runs at a time")
    if cfg.metric not in METRICS:
        raise ValueError(f"metric={cfg.metric!r} is invalid; valid: {', '.join(METRICS)}")
    if cfg.metric.startswith("eval/") and cfg.eval_episodes <= 0:
        raise ValueError("metric=eval/team_return needs eval_episodes > 0 (or metric=train/team_return)")
    for name in ("total_frames", "frames_per_batch", "threads", "eval_points", "final_points",
                 "bootstrap_resamples", "seeds_per_process"):
        _positive(name, getattr(cfg, name))
    for name in ("num_envs", "max_steps"):
        _positive(f"env.{name}", getattr(cfg.env, name))
    for name in ("eval_episodes", "reference_episodes"):
        if getattr(cfg, name) < 0:
            raise ValueError(f"{name}={getattr(cfg, name)} is invalid; valid: 0 or more episodes")
    if not 0 <= cfg.learn_margin < 1:
        raise ValueError(f"learn_margin={cfg.learn_margin} is invalid; valid: a share of the expert's margin in [0, 1)")


def _check_task(cfg: CompareConfig, task: CompareTask) -> None:
    """A task's split, seeds, budget and preset (its evaluation points: :func:`train_config`)."""
    if task.split not in SPLITS:
        raise ValueError(f"task {task.name}: split={task.split!r} is invalid; valid: {', '.join(SPLITS)}")
    seeds = task_seeds(cfg, task)
    wrong = [s for s in seeds if isinstance(s, bool) or not isinstance(s, int) or s < 0]
    if wrong or not seeds:
        raise ValueError(f"task {task.name}: seeds={seeds} is invalid; valid: one or more integers >= 0")
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"task {task.name}: seeds={seeds} repeat a seed; valid: distinct seeds")
    _positive(f"task {task.name}: total_frames", task.total_frames)
    frames(cfg, task)
    if task.preset is not None and not preset_path(task.preset).is_file():
        raise ValueError(f"task {task.name}: preset={task.preset!r} is not a file of marl_vlcm/conf/preset")
