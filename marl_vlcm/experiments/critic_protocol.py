"""``marl-vlcm critic-protocol``: the MA-VLCM training recipes compared under the critic evaluation protocol
(docs/design.md).

Collects the data once (``marl-vlcm collect``; each collection resumes): ID training (seed 0), conformal
calibration (ID worlds, seed 3), ID test (``split=id-test``: 100 episodes per world, seed 1) and OOD test
(``split=ood-test``, seed 2), with the Offroad planner hint on and off (the hint-off sets re-collect the
Offroad worlds only, with ``planner_hint: false``; RWARE has no planner and is shared). Then, for each
recipe, hint setting and seed, one ``marl-vlcm pretrain`` of the tiny MA-VLCM on forward clips with the
paper's current actions, at the SAME number of optimizer steps:

* ``td``: the paper's recipe, H-step return bootstrapped from an EMA target network (``target=td``);
* ``mc``: the Monte-Carlo return-to-go (``target=mc``, no bootstrap clips).

Each run is evaluated with ``marl-vlcm evaluate-critic`` (episode-bootstrap CIs, adaptive conformal on
k = 0, 1, 2, 5 episodes). A run lives in ``<root>/runs/<recipe>-hint-<on|off>-seed<s>``; its
``protocol.json`` records its configuration, and a rerun skips every run whose evaluation is finished with
the same configuration (a killed pretraining resumes from its trainer state; a run directory holding
another configuration is an error). Results: per world, recipe and hint setting, the mean over seeds with
a 95% CI from one bootstrap over test episodes shared by all seeds (every run is evaluated on the same
clips), the per-seed values with their own CIs, train s/step, and one line per comparison (TD vs MC, hint
on vs off) saying whether the CIs separate. Writes ``benchmarks/results/critic_protocol.json`` and ``.md``.

Run (the full grid: 2 recipes x 2 hint settings x 3 seeds; budget ``steps`` each; on the 2-core machine, two
runs at a time, a TD run of 300 steps takes ~28 min and an MC run ~18 min at the median step, the data
collection ~45 min):
``marl-vlcm critic-protocol [parallel=2]``. A smoke at tiny scale:
``tiny=true out=/tmp/critic_protocol`` (minutes). ``report=true`` runs nothing and writes the results of the
runs finished so far (the same settings select the plan; the files list the finished and unfinished runs).
"""

from __future__ import annotations

import dataclasses
import json
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_vlcm.critics.modes import ADAPTERS
from marl_vlcm.experiments.grid import CHECKOUT, hydra_value
from marl_vlcm.experiments.results import (
    RESULTS,
    check_choice,
    check_choices,
    command_line,
    machine,
    settings,
    write_texts,
)
from marl_vlcm.io import read_text

CRITICS = ("vlcm", "mlp")
RECIPES = {"td": ["target=td", "ema=0.99", "data.clip.bootstrap=true"],
           "mc": ["target=mc", "data.clip.bootstrap=false"]}
HINTS = ("on", "off")
METRICS = ("spearman", "mse", "mae", "bias", "picp", "mpiw")
# the clips a run reads: ``forward`` (the paper's evaluation setting: the H frames from a step on, with its
# current actions) or ``causal`` (the H frames up to a step, with the previous actions: what MAPPO's
# ``critic=vlcm`` has during a rollout, and the only checkpoints it accepts)
CLIPS = {"forward": ["data.clip.convention=forward", "data.clip.actions=current"],
         "causal": ["data.clip.convention=causal", "data.clip.actions=previous"]}
# what every run shares besides its clips: lr 1e-3 and 32 clips per episode (the best lr and clip density of
# the tiny model in benchmarks/bench_vlcm.py runs)
COMMON = ["data.clip.clips_per_episode=32", "lr=1e-3", "logger.wandb=false"]
# the settings that ``None`` leaves to the scale: the full protocol's, and (``tiny=true``) a minutes-long smoke of
# the whole protocol (not for results)
FULL = {"split_id": "id", "split_ood": "ood", "train_episodes": 100, "calib_episodes": 50, "test_episodes": 100,
        "max_steps": None, "steps": 300, "seeds": [0, 1, 2], "clips": 200, "bootstrap_resamples": 2000,
        "adapt_episodes": [0, 1, 2, 5]}
TINY = {"split_id": "tiny-id", "split_ood": "tiny-ood", "train_episodes": 5, "calib_episodes": 5, "test_episodes": 6,
        "max_steps": 12, "steps": 2, "seeds": [0, 1], "clips": 6, "bootstrap_resamples": 50,
        "adapt_episodes": [0, 1, 2]}
TINY_PRETRAIN = ["data.clip.horizon=6", "data.clip.clips_per_episode=4", "data.clip.shuffle_buffer=8",
                 "data.workers=0", "batch_size=4", "micro_batch=2", "model.gat_hidden=32", "model.gat_heads=2",
                 "warmup_steps=1", "stats_clips=16", "calibration_clips_per_episode=2"]
TINY_PRETRAIN_MLP = ["horizon=6", "batch_size=16"]


@dataclass
class CriticProtocolConfig:
    """The plan of ``marl-vlcm critic-protocol``. A setting left ``None`` takes the scale's value (:data:`FULL`,
    or :data:`TINY` with ``tiny=true``); one given on the command line wins either way.

    Attributes:
        root: data and runs (collections in ``<root>/data``, runs in ``<root>/runs*``, logs in ``<root>/logs``).
        out: results path without suffix (``.json`` and ``.md`` are written); ``None``:
            ``benchmarks/results/critic_protocol[_causal|_mlp][_<tag>]`` of the checkout.
        recipes: the pretraining recipes (:data:`RECIPES`: ``td``, ``mc``).
        hints: the Offroad planner-hint settings (``on``, ``off``).
        seeds: the pretraining seeds of every recipe and hint setting (``None``: ``[0, 1, 2]``).
        steps: optimizer steps of every run, equal for all recipes (``None``: 300).
        critic: ``vlcm``: ``marl-vlcm pretrain``; ``mlp``: the observation-MLP control (``marl-vlcm
            pretrain-mlp`` on the same training episodes and target; its runs go to ``<root>/runs-mlp`` and
            ``out`` gets an ``_mlp`` suffix; it has no intervals, so its PICP is not a coverage).
        adapters: what the MA-VLCM's pretraining adds to its backbone (``model.adapters``: ``none``, ``lora``).
        clips_kind: ``forward``: the paper's evaluation clips; ``causal``: the clips of MAPPO's ``critic=vlcm``
            (its runs go to ``<root>/runs-causal`` and ``out`` gets a ``_causal`` suffix).
        threads: torch threads per job (0 or ``None``: torch's default).
        parallel: collections and runs at a time (each logs to its log file instead of the terminal).
        split_id / split_ood: the split presets of the ID and OOD data (``None``: ``id`` / ``ood``).
        train_episodes / calib_episodes / test_episodes: episodes per world of the training, calibration and
            test sets (``None``: 100 / 50 / 100).
        max_steps: episode cap of every collected world (``None``: the worlds' own; 12 with ``tiny``).
        clips: test clips per world (``None``: 200).
        bootstrap_resamples: bootstrap resamples (``None``: 2000), also ``evaluate-critic``'s.
        adapt_episodes: ``evaluate-critic``'s adaptive-conformal ``k`` (``None``: ``[0, 1, 2, 5]``).
        pretrain_overrides: more pretrain settings (every run; ``key=value``, merged last).
        tag: a variant of the plan on the same data (another backbone or budget, say): its runs are
            ``<tag>-<recipe>-hint-<h>-seed<s>``, its results ``critic_protocol[_causal]_<tag>.{json,md}``.
        tiny: a minutes-long smoke at tiny scale (not for results): :data:`TINY` for the settings left ``None``,
            and :data:`TINY_PRETRAIN` (or :data:`TINY_PRETRAIN_MLP`) before ``pretrain_overrides``.
        report: run nothing: write the results of the runs finished so far (a partial grid).
    """

    root: str = str(CHECKOUT / "runs" / "critic_protocol")
    out: str | None = None
    recipes: list[str] = field(default_factory=lambda: list(RECIPES))
    hints: list[str] = field(default_factory=lambda: list(HINTS))
    seeds: list[int] | None = None
    steps: int | None = None
    critic: str = "vlcm"
    adapters: str = "lora"
    clips_kind: str = "forward"
    threads: int | None = 1
    parallel: int = 1
    split_id: str | None = None
    split_ood: str | None = None
    train_episodes: int | None = None
    calib_episodes: int | None = None
    test_episodes: int | None = None
    max_steps: int | None = None
    clips: int | None = None
    bootstrap_resamples: int | None = None
    adapt_episodes: list[int] | None = None
    pretrain_overrides: list[str] = field(default_factory=list)
    tag: str | None = None
    tiny: bool = False
    report: bool = False


def validate(cfg: CriticProtocolConfig) -> None:
    """Refuse a setting out of its choices before anything is collected or run."""
    check_choices("recipes", cfg.recipes, list(RECIPES))
    check_choices("hints", cfg.hints, list(HINTS))
    check_choice("critic", cfg.critic, CRITICS)
    check_choice("adapters", cfg.adapters, ADAPTERS)
    check_choice("clips_kind", cfg.clips_kind, list(CLIPS))
    if cfg.parallel < 1:
        raise ValueError(f"parallel={cfg.parallel} is invalid; valid: a positive number of jobs at a time")
    if cfg.tag is not None and not cfg.tag.replace("-", "").replace("_", "").isalnum():
        raise ValueError(f"tag={cfg.tag!r} is invalid; valid: letters, digits, '-' and '_'")


def scaled(cfg: CriticProtocolConfig) -> CriticProtocolConfig:
    """``cfg`` with every setting it leaves ``None`` taken from its scale (:data:`FULL` or :data:`TINY`), the
    tiny pretrain overrides before its own, ``threads`` 0 as ``None`` and ``out`` resolved."""
    scale = TINY if cfg.tiny else FULL
    values = {k: (v if getattr(cfg, k) is None else getattr(cfg, k)) for k, v in scale.items()}
    extra = ((TINY_PRETRAIN_MLP if cfg.critic == "mlp" else TINY_PRETRAIN) if cfg.tiny else []) + cfg.pretrain_overrides
    out = cfg.out
    if out is None:
        name = "critic_protocol" + {"runs": "", "runs-causal": "_causal", "runs-mlp": "_mlp"}[
            runs_dir_name(cfg.critic, cfg.clips_kind)]
        out = str(RESULTS / (name + (f"_{cfg.tag}" if cfg.tag else "")))
    return dataclasses.replace(cfg, **values, pretrain_overrides=list(extra), threads=cfg.threads or None, out=out)


def runs_dir_name(critic: str, clips_kind: str) -> str:
    """The folder under ``root`` that holds a plan's runs."""
    return "runs-mlp" if critic == "mlp" else "runs-causal" if clips_kind == "causal" else "runs"


def split_worlds(split: str) -> list[dict[str, Any]]:
    """The worlds of a split preset (``marl_vlcm/conf/split``), as ``{env, name, overrides}``."""
    import contextlib

    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra
    from omegaconf import OmegaConf

    from marl_vlcm.jobs import collect

    collect.register_configs()
    # under the CLI, Hydra is initialized already (with the same presets package)
    context = contextlib.nullcontext() if GlobalHydra.instance().is_initialized() else \
        initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3")
    with context:
        cfg = OmegaConf.to_container(compose("collect", overrides=[f"split={split}"]), resolve=True)
    return [{"env": w["env"], "name": w["name"] or w["env"], "overrides": dict(w["overrides"])} for w in cfg["worlds"]]


def is_offroad(world: dict[str, Any]) -> bool:
    from marl_vlcm.envs.info import world_family

    return world_family(world["env"]) == "offroad"


def run_logged(args: list[str], log: Path, threads: int | None, echo: bool = True) -> None:
    """``marl-vlcm <args>`` in a subprocess (:func:`marl_vlcm.experiments.grid.run_job`), output kept in ``log`` and,
    with ``echo``, shown (its progress bars; off when runs go in parallel, whose bars would interleave)."""
    from marl_vlcm.experiments.grid import run_job

    run_job(args[0], args[1:], log, threads, echo)


def collect_data(args: CriticProtocolConfig, root: Path) -> dict[str, dict[str, list[str]]]:
    """Collect (or resume) every set; ``{hint: {set: [dataset dirs]}}``. The hint-on directory holds every
    world (only the RWARE ones when just hint off is asked for); the hint-off one the Offroad worlds with
    ``planner_hint: false``, and hint off reads RWARE from the hint-on directory. ``report=true`` collects
    nothing (the report reads the finished runs alone)."""
    sets = {"train": (args.split_id, 0, args.train_episodes), "calib": (args.split_id, 3, args.calib_episodes),
            "test-id": (args.split_id, 1, args.test_episodes), "test-ood": (args.split_ood, 2, args.test_episodes)}
    dirs: dict[str, dict[str, list[str]]] = {hint: {} for hint in args.hints}
    pending: list[tuple[list[str], Path, Path]] = []  # (command, stamp, log) of each unfinished collection
    for name, (split, seed, episodes) in sets.items():
        worlds = split_worlds(split)
        shared = [w for w in worlds if not is_offroad(w)]
        unhinted = [{**w, "overrides": {**w["overrides"], "planner_hint": False}} for w in worlds if is_offroad(w)]
        collections = {"on": worlds if "on" in args.hints else shared, "off": unhinted if "off" in args.hints else []}
        for hint, mine in collections.items():
            out = root / "data" / f"hint-{hint}" / name
            def command_for(chosen: list[dict], seed=seed, episodes=episodes, out=out) -> list[str]:
                return ["collect", f"worlds={hydra_value(chosen)}", f"seed={seed}", f"episodes={episodes}",
                        f"out_dir={out}", *([f"max_steps={args.max_steps}"] if args.max_steps else [])]

            command = command_for(mine)
            # a finished collection of every world (hints on and off asked for) also serves the RWARE subset
            accepted = [command, command_for(worlds)] if hint == "on" else [command]
            done = out / "protocol-collect.json"  # written after a finished collection, with its command
            if mine and not (done.exists() and json.loads(done.read_text()) in accepted):
                pending.append((command, done, root / "logs" / f"collect-hint-{hint}-{name}.log"))
        on, off = root / "data" / "hint-on" / name, root / "data" / "hint-off" / name
        if "on" in args.hints:
            dirs["on"][name] = [str(on / w["name"]) for w in worlds]
        if "off" in args.hints:
            dirs["off"][name] = [str(on / w["name"]) for w in shared] + [str(off / w["name"]) for w in unhinted]

    def collect(command: list[str], done: Path, log: Path) -> None:
        run_logged(command, log, args.threads, echo=args.parallel == 1)  # a killed collection resumes
        done.write_text(json.dumps(command))

    if args.report:  # the report reads the finished runs alone (their data need not be kept)
        return dirs
    with ThreadPoolExecutor(max_workers=args.parallel) as pool:  # the collections write disjoint directories
        for future in [pool.submit(collect, *job) for job in pending]:
            future.result()
    return dirs


def run_config(args: CriticProtocolConfig, recipe: str, hint: str, seed: int, data: dict[str, list[str]],
               run_dir: Path) -> dict[str, Any]:
    """One run of the plan: its pretraining job, config and group choices (composed once from the recipe's and
    the clips' settings, then this run's data, budget and seed and ``pretrain_overrides`` merged in, in that order)
    and its evaluation config."""
    from marl_vlcm import configs
    from marl_vlcm.jobs.evaluate_critic import EvaluateCriticConfig

    extra = configs.dotlist(args.pretrain_overrides, "pretrain_overrides")
    if args.critic == "mlp":  # the observation-MLP control: the same training episodes, gamma, horizon and target
        job, (base, choices) = "pretrain-mlp", configs.compose("pretrain-mlp")
        settings = {"data": data["train"], "target": recipe}
    else:
        job, (base, choices) = "pretrain", configs.compose("pretrain", [*CLIPS[args.clips_kind], *COMMON,
                                                                        *RECIPES[recipe]])
        settings = {"data.train": data["train"], "data.calibration": data["calib"], "model.adapters": args.adapters,
                    "checkpoint_every": max(1, args.steps // 4)}
    settings.update({"steps": args.steps, "seed": seed, "threads": args.threads or None, "run_dir": str(run_dir),
                     **extra})
    evaluate = EvaluateCriticConfig(checkpoint=str(run_dir / "checkpoint"),
                                    splits={"id": data["test-id"], "ood": data["test-ood"]}, clips=args.clips,
                                    bootstrap_resamples=args.bootstrap_resamples,
                                    adapt_episodes=list(args.adapt_episodes),
                                    run_dir=str(run_dir / "evaluation"))
    return {"recipe": recipe, "planner_hint": hint == "on", "seed": seed, "job": job,
            "pretrain": configs.merged(base, settings), "choices": choices, "evaluate": evaluate}


def grid_run(config: dict[str, Any], run_dir: Path):
    """One run of the plan for the grid runner: its pretraining (resumed from ``trainer_state.pt``) and its
    evaluation, each started from its config; its record (``protocol.json``): the recipe, hint and seed and both
    resolved configs."""
    from marl_vlcm import configs
    from marl_vlcm.experiments.grid import GridRun, Step

    log, job, evaluation = run_dir / "run.log", config["job"], run_dir / "evaluation"
    resume = run_dir / "trainer_state.pt" if job == "pretrain" else None  # pretrain-mlp takes a minute
    evaluate_skip = (*configs.NOT_RESULTS, "checkpoint")
    record = {"recipe": config["recipe"], "planner_hint": config["planner_hint"], "seed": config["seed"],
              "pretrain": configs.resolved(config["pretrain"]),
              "evaluate": configs.resolved(config["evaluate"], evaluate_skip)}
    defaults = {"pretrain": configs.resolved(type(config["pretrain"])()),
                "evaluate": configs.resolved(type(config["evaluate"])(), evaluate_skip)}
    return GridRun(run_dir.name, run_dir, [
        Step.of(job, config["pretrain"], config["choices"], run_dir / "summary.json", log, resume),
        Step.of("evaluate-critic", config["evaluate"], {}, evaluation / "evaluation.json", log)], record=record,
        defaults=defaults)


def run_result(config: dict[str, Any], run_dir: Path) -> dict[str, Any]:
    """What the aggregation reads of a finished run: its steps, train time per step and evaluation."""
    from marl_vlcm.experiments.grid import read_json

    summary = read_json(run_dir / "summary.json")
    evaluation = run_dir / "evaluation"
    step_seconds = run_dir / "csv" / "scalars" / "time" / "s_per_step.csv"  # every step, across resumes
    if step_seconds.exists():
        seconds = {int(step): float(value) for step, value in
                   (line.split(",") for line in step_seconds.read_text().splitlines() if line)}
        # the median: a step that spanned a pause (a stopped or suspended job) does not move it
        train_wall_s, s_per_step = sum(seconds.values()), float(np.median(list(seconds.values())))
    elif "final" in summary:
        train_wall_s, s_per_step = summary.get("train_wall_s"), summary["final"].get("time/s_per_step")
    else:  # pretrain-mlp: its wall-clock (reading the data included)
        train_wall_s, s_per_step = summary["wall_s"], summary["wall_s"] / summary["steps"]
    return {"seed": config["seed"], "steps": summary["steps"], "train_wall_s": train_wall_s, "s_per_step": s_per_step,
            "evaluation": read_json(evaluation / "evaluation.json"), "predictions": str(evaluation / "predictions.csv")}


def read_predictions(path: str) -> dict[tuple[str, str], dict[str, np.ndarray]]:
    """``{(split, world): {truth, pred, lower, upper, episode}}`` of an ``evaluate-critic`` predictions.csv (or
    its ``.gz``, as kept runs store it)."""
    rows: dict[tuple[str, str], list[list[float]]] = {}
    lines = read_text(path).splitlines()
    header = lines[0].split(",")
    for line in lines[1:]:
        cells = line.split(",")
        rows.setdefault((cells[0], cells[1]), []).append([float(c) for c in cells[2:]])
    return {key: dict(zip(header[2:], np.asarray(v).T)) for key, v in rows.items()}


def seed_mean_ci(per_seed: list[dict[str, np.ndarray]], resamples: int, seed: int = 0) -> dict[str, Any]:
    """The mean over seeds of every metric with a 95% CI from one episode bootstrap shared by the seeds
    (each seed's predictions of the same test clips, so a resample draws the same episodes for all)."""
    from marl_vlcm.jobs.evaluate_critic import value_metrics
    from marl_vlcm.metrics import cluster_bootstrap

    truth, episodes = per_seed[0]["truth"], per_seed[0]["episode"]
    for p in per_seed[1:]:
        if not (np.allclose(p["truth"], truth) and np.array_equal(p["episode"], episodes)):
            raise ValueError("the runs were evaluated on different clips: their predictions do not line up")

    def mean_metrics(i: np.ndarray) -> dict[str, float]:
        values = [value_metrics(p["pred"][i], truth[i], p["lower"][i], p["upper"][i]) for p in per_seed]
        return {k: float(np.mean([v[k] for v in values])) for k in METRICS}

    ci = cluster_bootstrap(mean_metrics, episodes, resamples=resamples, seed=seed)
    return {**mean_metrics(np.arange(len(truth))), "ci": {k: list(v) for k, v in ci.items()},
            "clips": int(len(truth)), "episodes": int(len(np.unique(episodes)))}


def adaptive_mean_ci(per_seed: list[dict[str, np.ndarray]], rows: list[list[dict[str, Any]]], resamples: int,
                     seed: int = 0) -> list[dict[str, Any]]:
    """Adaptive coverage per k as the mean over seeds with a 95% CI from one episode bootstrap shared by the
    seeds: each seed's test intervals widened by its recorded margin shift, on the held-out episodes
    (from ``max(k)`` on) that ``evaluate-critic`` scores every k on."""
    from marl_vlcm.metrics import cluster_bootstrap

    ks = [row["k"] for row in rows[0]]
    truth, episodes = per_seed[0]["truth"], per_seed[0]["episode"]
    held = episodes >= max(ks)
    out = []
    for i, k in enumerate(ks):
        shifts = [r[i]["margin_shift"] for r in rows]
        bounds = [(p["lower"][held] - shift, p["upper"][held] + shift) for p, shift in zip(per_seed, shifts)]

        def figures(j: np.ndarray, bounds=bounds) -> dict[str, float]:
            y = truth[held][j]
            return {"picp": float(np.mean([np.mean((y >= lo[j]) & (y <= hi[j])) for lo, hi in bounds])),
                    "mpiw": float(np.mean([np.mean(hi[j] - lo[j]) for lo, hi in bounds]))}

        ci = cluster_bootstrap(figures, episodes[held], resamples=resamples, seed=seed)
        out.append({"k": k, **figures(np.arange(int(held.sum()))), "ci": {m: list(v) for m, v in ci.items()},
                    "per_seed_ci": {m: [r[i]["ci"][m] for r in rows] for m in ("picp", "mpiw")}})
    return out


def aggregate(runs: dict[tuple[str, str, int], dict[str, Any]], resamples: int) -> dict[str, Any]:
    """Per (hint, recipe, split, world): the seed mean with its CI, the per-seed figures with theirs, and the
    adaptive coverage per k (the seed mean with its CI, and the per-seed CIs)."""
    groups: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for (recipe, hint, _), run in runs.items():  # in the plan's order: hint, recipe, seed
        groups.setdefault((hint, recipe), []).append(run)
    out: dict[str, Any] = {}
    for (hint, recipe), members in groups.items():
        predictions = [read_predictions(r["predictions"]) for r in members]
        entry = out.setdefault(f"hint-{hint}", {}).setdefault(recipe, {
            "seeds": [r["seed"] for r in members],
            "steps": [r["steps"] for r in members], "s_per_step": [r["s_per_step"] for r in members],
            "train_wall_s": [r["train_wall_s"] for r in members], "worlds": {}})
        for split, world in predictions[0]:
            per_seed = [r["evaluation"]["splits"][split]["worlds"][world] for r in members]
            adaptive = [r["evaluation"]["splits"][split].get("adaptive", {}).get(world, []) for r in members]
            entry["worlds"][f"{split}/{world}"] = {
                "mean": seed_mean_ci([p[(split, world)] for p in predictions], resamples),
                "per_seed": [{**{k: m[k] for k in METRICS}, "ci": m["ci"]} for m in per_seed],
                "adaptive": adaptive_mean_ci([p[(split, world)] for p in predictions], adaptive, resamples)
                if adaptive[0] else []}
    return out


def comparisons(results: dict[str, Any]) -> list[dict[str, Any]]:
    """One row per comparison (TD vs MC within a hint setting, hint on vs off within a recipe), world and
    metric: both seed means with their CIs and whether the CIs separate."""
    from marl_vlcm.experiments.stats import intervals_separate

    pairs = []
    for hint, recipes in results.items():
        if {"td", "mc"} <= set(recipes):
            pairs.append((f"{hint}: td vs mc", recipes["td"], recipes["mc"]))
    if {"hint-on", "hint-off"} <= set(results):
        for recipe in results["hint-on"]:
            if recipe in results["hint-off"]:
                pairs.append((f"{recipe}: hint on vs off", results["hint-on"][recipe], results["hint-off"][recipe]))
    rows = []
    for label, a, b in pairs:
        for world in a["worlds"]:
            if world not in b["worlds"]:
                continue
            for metric in METRICS:
                ma, mb = a["worlds"][world]["mean"], b["worlds"][world]["mean"]
                rows.append({"comparison": label, "world": world, "metric": metric, "a": ma[metric],
                             "a_ci": ma["ci"][metric],
                             "b": mb[metric], "b_ci": mb["ci"][metric],
                             "separate": intervals_separate(ma["ci"][metric], mb["ci"][metric])})
    return rows


def cell(value: float, ci: list[float]) -> str:
    from marl_vlcm.metrics import format_with_ci

    return format_with_ci(value, ci, ".3f")


def markdown(results: dict[str, Any], rows: list[dict[str, Any]], meta: dict[str, Any]) -> str:
    lines = ["# MA-VLCM recipes under the critic evaluation protocol", "",
             f"Command: `{meta['command']}`; {meta['machine']['cores']} cores, {meta['machine']['date']}. "
             "Each cell: mean over seeds [95% CI, one episode bootstrap shared by the seeds]; per seed: value "
             "[its own CI]. A difference whose CIs overlap is not a finding.", ""]
    if meta.get("other_records"):
        keys = sorted({k for differing in meta["other_records"].values() for k in differing})
        lines += [f"Kept runs of other settings: {len(meta['other_records'])} runs were made with a record that "
                  f"differs from this plan's (in {', '.join(f'`{k}`' for k in keys[:8])}; each run in the JSON's "
                  "`other_records`); their figures are of the runs as they were made.", ""]
    if meta["unfinished_runs"]:
        lines += [f"Partial grid: {len(meta['finished_runs'])} runs finished; not yet: "
                  f"{', '.join(meta['unfinished_runs'])} (the same command without `report=true` continues).", ""]
    for hint, recipes in results.items():
        lines += [f"## Planner hint {hint.removeprefix('hint-')}", ""]
        for recipe, r in recipes.items():
            lines.append(f"- `{recipe}`: seeds {r['seeds']}, {r['steps'][0]} optimizer steps each, "
                         f"train {np.mean([s or np.nan for s in r['s_per_step']]):.3f} s/step (median step), "
                         f"{np.mean([(s or np.nan) * n for s, n in zip(r['s_per_step'], r['steps'])]) / 60:.1f} "
                         "min per run at that rate")
        lines += ["", "| world | metric | " + " | ".join(f"{rc} mean [CI] | {rc} per seed" for rc in recipes) + " |",
                  "|---|---|" + "---|---|" * len(recipes)]
        worlds = list(next(iter(recipes.values()))["worlds"])
        for world in worlds:
            for metric in METRICS:
                cells = []
                for r in recipes.values():
                    w = r["worlds"].get(world)
                    if w is None:
                        cells += ["", ""]
                        continue
                    cells += [cell(w["mean"][metric], w["mean"]["ci"][metric]),
                              "; ".join(cell(s[metric], s["ci"][metric]) for s in w["per_seed"])]
                lines.append(f"| {world} | {metric} | " + " | ".join(cells) + " |")
        lines += ["", "Coverage (PICP) and width (MPIW) after recalibrating the conformal margin on a world's first "
                  "k episodes, mean over seeds [95% CI] on its episodes from the largest k on; per-seed CIs in the "
                  "JSON:", "",
                  "| world | " + " | ".join(f"{rc} k={a['k']}" for rc, r in recipes.items()
                                           for a in next(iter(r["worlds"].values()))["adaptive"]) + " |",
                  "|---|" + "---|" * sum(len(next(iter(r["worlds"].values()))["adaptive"]) for r in recipes.values())]
        for world in worlds:
            lines.append(f"| {world} | " + " | ".join(f"{cell(a['picp'], a['ci']['picp'])}, "
                                                      f"MPIW {cell(a['mpiw'], a['ci']['mpiw'])}"
                                                      for r in recipes.values()
                                                      for a in r["worlds"].get(world, {}).get("adaptive", [])) + " |")
        lines.append("")
    lines += ["## Comparisons", "", "One line per comparison, world and metric: do the seed-mean CIs separate?", ""]
    for row in rows:
        verdict = "CIs separate" if row["separate"] else "CIs overlap: no conclusion"
        lines.append(f"- {row['comparison']}, {row['world']}, {row['metric']}: {cell(row['a'], row['a_ci'])} vs "
                     f"{cell(row['b'], row['b_ci'])}: {verdict}")
    return "\n".join(lines) + "\n"


def run(cfg: CriticProtocolConfig) -> dict[str, Any]:
    """Collect, pretrain and evaluate the plan (or, ``report=true``, read its finished runs), then write the
    results; the payload of the JSON."""
    validate(cfg)
    command = command_line("critic-protocol", cfg)
    args = scaled(cfg)
    root = Path(args.root).resolve()
    started = time.perf_counter()
    data = collect_data(args, root)
    plan = [(recipe, hint, seed) for hint in args.hints for recipe in args.recipes for seed in args.seeds]
    from marl_vlcm.experiments.grid import file_logger, other_records, run_grid

    runs_dir = runs_dir_name(args.critic, args.clips_kind)
    prefix = f"{args.tag}-" if args.tag else ""
    names = {key: f"{prefix}{key[0]}-hint-{key[1]}-seed{key[2]}" for key in plan}
    configs = {key: run_config(args, *key, data[key[1]], root / runs_dir / names[key]) for key in plan}
    grid_runs = [grid_run(configs[key], root / runs_dir / names[key]) for key in plan]
    finished = run_grid(grid_runs, parallel=args.parallel,
                        threads=args.threads, report_only=args.report, record_name="protocol.json",
                        log=file_logger(root / "logs" / "critic_protocol.log"), desc="critic protocol", echo=True)
    # the plan's order, which aggregate keeps
    runs = {key: run_result(configs[key], root / runs_dir / names[key]) for key in plan if finished[names[key]]}
    if not runs:
        raise SystemExit("report=true: no run of this plan is finished yet")
    results = aggregate(runs, args.bootstrap_resamples)
    rows = comparisons(results)
    meta = {"machine": machine(), "command": command, "settings": settings(args),
            "common_overrides": CLIPS[args.clips_kind] + COMMON, "recipes": {r: RECIPES[r] for r in args.recipes},
            "finished_runs": [names[key] for key in runs],
            "unfinished_runs": [names[key] for key in plan if key not in runs],
            "other_records": other_records(grid_runs),
            "wall_s": time.perf_counter() - started}
    out = Path(args.out)
    payload = {**meta, "results": results, "comparisons": rows}
    write_texts(out, ((".json", json.dumps(payload, indent=1)), (".md", markdown(results, rows, meta))))
    print(f"wrote {out.with_suffix('.json')} and {out.with_suffix('.md')}")
    return payload


def register_configs() -> None:
    """Store :class:`CriticProtocolConfig` as Hydra's ``critic-protocol`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="critic-protocol", node=CriticProtocolConfig)
