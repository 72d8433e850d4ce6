"""``marl-vlcm compare checkpoint=VLCM mlp_checkpoint=MLP``: does a pretrained critic make MAPPO learn better
or faster than a learned one, in and out of distribution?

The defaults are the protocol (docs/compare.md), with the planner hint off for the actor and every critic:
Offroad ID (``offroad-3ag``, terrain 0) and OOD (terrain 7; the 5-robot team on terrain 7; two constraints stated
in the prompt only, ``keep_out_north`` seen in pretraining and ``keep_out_west`` held out), ``preset=offroad``,
1,228,800 frames, 5 seeds; RWARE ``rware-tiny-2ag`` (ID) and ``rware-tiny-4ag`` (OOD), ``preset=rware``, 5M
frames, 3 seeds, with ``mlp``, ``mlp-pretrained`` and ``vlcm-head``. Critics (:data:`CRITICS`): ``mlp`` (MAPPO's
own), ``mlp-obs``, ``mlp-pretrained``, ``mlp-pretrained-frozen``, ``vlcm-frozen``, ``vlcm-head`` and ``vlcm-lora``
(top layer); every one but ``mlp`` without value normalisation, so each contrast of :data:`CONTRASTS` (a paired
difference over seeds, paired t-test, Holm-corrected over the report) differs in one thing. ``checkpoints`` /
``mlp_checkpoints`` give MAPPO seed k the pretraining seed k mod their length.

Every run is a ``marl-vlcm train`` subprocess in ``<run_dir>/<task>/<critic>/seed<k>``, started from its
resolved train config (:func:`config.train_config`, written once as the run's ``config.yaml``) and run by the
grid runner (:mod:`marl_vlcm.experiments.grid`, whose docstring states when a finished run is reused, resumed
or rerun; a rerun one is kept in ``seed<k>.stale<n>``). A run's record (``compare_run.json``) holds its
resolved train config and checkpoint fingerprints, and its ``code.json`` the modules it imported;
its replay check reruns it up to its first evaluation (:func:`runs.replay_differences`). ``compare.log`` says
what happened to each run.

The job's modules: :mod:`.config` (tasks, critics, each run's train config, validation), :mod:`.runs` (the grid),
:mod:`.references` (expert and random returns), :mod:`marl_vlcm.experiments.stats` (every statistic) and
:mod:`.report` (``report.md``). Outputs (``run_dir``): ``results.json``; per task a plot of the return (95%
t-bands over seeds, expert and random lines) beside the critic's on-policy explained variance and
Spearman; the paired contrasts; per world family rliable aggregates (IQM, mean and optimality gap with
stratified-bootstrap CIs, probability of improvement over ``mlp``, performance profiles); ``report.md`` and a
self-contained ``report.html``.
"""

from __future__ import annotations

from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from marl_vlcm.experiments import grid
from marl_vlcm.experiments.compare import config as _config
from marl_vlcm.experiments.compare.config import (
    BASELINE,
    CONTRASTS,
    CRITICS,
    SAMPLED,
    VALUE_KEYS,
    CompareConfig,
    CompareTask,
    default_tasks,
    frames,
    task_critics,
    task_seeds,
    train_config,
)
from marl_vlcm.experiments.compare.references import reference_returns
from marl_vlcm.experiments.compare.runs import RECORD, checkpoint_provenance, grid_runs, jobs, run_key

__all__ = ["BASELINE", "CONTRASTS", "CRITICS", "CompareConfig", "CompareTask", "default_tasks", "frames",
           "register_configs", "run", "task_seeds", "train_config", "validate"]

# runs per task (on every task of a family) below which the rliable aggregates are not computed: a
# bootstrap over fewer seeds gives intervals that mean nothing
MIN_AGGREGATE_RUNS = 3


_VALIDATED: dict[str, list[Any]] = {}  # config -> its runs' train configs (the CLI validates, then runs)


def validate(cfg: CompareConfig) -> list[tuple[Any, dict[str, str]]]:
    """Check every setting (:func:`config.validate`), then build the train config of every run
    (:func:`config.train_config`) and check it with the train job's own validation, all before the first run;
    the configs and their group choices, in the grid's order."""
    import json

    from marl_vlcm.jobs import train

    _config.validate(cfg)
    key = json.dumps(asdict(cfg), sort_keys=True, default=str)
    if key not in _VALIDATED:
        root = Path(cfg.run_dir)
        built = []
        for task, critic, seed in jobs(cfg):
            name = run_key(task, critic, seed)
            try:
                config, choices = train_config(cfg, task, critic, seed, root / task.name / critic / f"seed{seed}")
                train.validate(config)
            except Exception as error:  # the merge's and the train job's errors both name the bad value
                raise ValueError(f"run {name}: marl-vlcm train refuses its config: {error}") from error
            built.append((config, choices))
        _VALIDATED.clear()
        _VALIDATED[key] = built
    return _VALIDATED[key]


def run(cfg: CompareConfig) -> dict[str, Any]:
    from marl_vlcm.envs.info import world_family
    from marl_vlcm.experiments import stats
    from marl_vlcm.experiments.compare.report import report
    from marl_vlcm.experiments.launchers import make_launcher
    from marl_vlcm.experiments.report import write_reports
    from marl_vlcm.plots import plot_bands

    configs = validate(cfg)
    from marl_vlcm.run_dir import check_run_dir

    check_run_dir("compare", cfg.run_dir)  # no compare over another job's outputs (train, pretrain, collect)
    root = Path(cfg.run_dir)
    root.mkdir(parents=True, exist_ok=True)
    log = grid.file_logger(root / "compare.log")
    code = grid.code_version()
    log(f"compare: code {code}")
    runs = grid_runs(cfg, root, configs)
    launcher = None if cfg.report_only else make_launcher(cfg.launcher, dict(cfg.launcher_options), root)
    finished = grid.run_grid(runs, parallel=cfg.parallel, threads=cfg.threads, report_only=cfg.report_only,
                             record_name=RECORD, log=log, desc="compare", seeds_per_process=cfg.seeds_per_process,
                             launcher=launcher)
    summaries = {run.name: grid.read_json(run.steps[0].done) for run in runs if finished[run.name]}
    pending = [run.name for run in runs if not finished[run.name]]
    by_task: dict[str, dict[str, list[dict]]] = {
        t.name: {c: [summaries[k] for s in task_seeds(cfg, t) if (k := run_key(t, c, s)) in summaries]
                 for c in task_critics(cfg, t)} for t in cfg.tasks}
    by_task = {t: {c: r for c, r in critics.items() if r} for t, critics in by_task.items()}
    tasks = [t for t in cfg.tasks if by_task[t.name]]
    if not tasks:
        raise SystemExit(f"report_only: no run of this grid is finished yet in {root}")
    if pending:
        log(f"report of a partial grid: {len(runs) - len(pending)} of {len(runs)} runs finished")
    results: dict[str, Any] = {"config": {k: v for k, v in asdict(cfg).items() if k != "defaults"}, "code": code,
                               "checkpoints": checkpoint_provenance(cfg), "pending_runs": pending,
                               "other_records": grid.other_records(runs), "tasks": {}}
    for task in tasks:
        refs = reference_returns(task.env, task.overrides, cfg.env.max_steps, cfg.reference_episodes,
                                 root / "references.json")
        entry = {"split": task.split, "env": task.env, "overrides": task.overrides,
                 **stats.task_statistics(by_task[task.name], refs, cfg.metric, list(VALUE_KEYS), cfg.final_points,
                                         cfg.learn_margin, SAMPLED,
                                         planned={c: len(task_seeds(cfg, task)) for c in task_critics(cfg, task)})}
        results["tasks"][task.name] = entry
        panels = [(label, {c: tuple(np.asarray(entry["curves"][c][key][f]) for f in ("frames", "mean", "low", "high"))
                           + (entry["curves"][c][key]["n"],) for c in entry["curves"]})
                  for key, label in ((cfg.metric, cfg.metric.replace("/", " ")), *VALUE_KEYS.items())]
        plot_bands(panels, root / f"{task.name}.png", f"{task.name} ({task.split.upper()})", refs)
    # the paired contrasts whose critics the task runs, Holm-corrected together across tasks
    for task in tasks:
        ran = task_critics(cfg, task)
        contrasts = [c for c in CONTRASTS if all(x == "best" or x in ran for x in c[1:])]
        results["tasks"][task.name]["contrasts"] = stats.task_contrasts(
            results["tasks"][task.name], contrasts, len(task_seeds(cfg, task)))
    results["contrast_family"] = stats.correct_contrasts({t.name: results["tasks"][t.name]["contrasts"]
                                                          for t in tasks})
    families: dict[str, list[str]] = {}
    for task in tasks:
        families.setdefault(world_family(task.env), []).append(task.name)
    results["aggregate"] = stats.family_aggregates(families, results["tasks"], cfg.critics, BASELINE,
                                                   cfg.bootstrap_resamples, MIN_AGGREGATE_RUNS, root)
    text = report(cfg, tasks, results["tasks"], results["aggregate"], pending, MIN_AGGREGATE_RUNS,
                  results["contrast_family"], results["checkpoints"], results["other_records"])
    write_reports(root, text, "marl-vlcm critic comparison")
    grid.write_json(root / "results.json", results)
    print(text)
    return results


def register_configs() -> None:
    """Store :class:`CompareConfig` as Hydra's ``compare`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="compare", node=CompareConfig)
