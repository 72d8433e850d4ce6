"""``marl-vlcm compare checkpoint=VLCM mlp_checkpoint=MLP``: does a pretrained critic make MAPPO learn better
or faster than a learned one, in and out of distribution?

The defaults are the protocol: Offroad ID (``offroad-3ag``, terrain 0) and OOD (terrain 7; the 5-robot team
on terrain 7; ``avoid_rough`` on terrain 7, a new prompt), ``preset=offroad``, 614,400 frames (32 batches;
1,228,800 on ``avoid_rough``), 5 seeds; RWARE ``rware-tiny-2ag`` (ID) and ``rware-tiny-4ag`` (OOD),
``preset=rware``, ``budgets.rware`` frames, 3 seeds. Critics: ``mlp`` (from scratch), ``mlp-pretrained``
(``marl-vlcm pretrain-mlp`` on the VLCM's dataset and targets: the control for "pretrained"), ``vlcm-frozen``
and ``vlcm-lora``. Every run gets the task's preset (its ``critic.*`` keys only for the MLP critics) and the
same frames; the VLCM critics also need ``algorithm.value_norm=false``.

Every run is a ``marl-vlcm train`` subprocess in ``<run_dir>/<task>/<critic>/seed<k>``. A finished run is
reused only when its train arguments, the code version (a hash of the training code in the run's scope,
:func:`out_of_scope`) and the fingerprints of the checkpoints it loads equal those recorded beside it
(``compare_run.json``), or when only the code differs and this code replays its first iteration exactly
(:func:`replays_exactly`: an edit that changes no computation of the run); otherwise it is moved to
``seed<k>.stale`` and rerun, and ``compare.log`` says why. A killed run with a matching record resumes from
its checkpoint.

Outputs (``run_dir``): ``results.json``; per task a plot of the return (95% bootstrap bands over seeds,
expert and random lines) beside the critic's on-policy explained variance and Spearman; per world family
rliable aggregates (IQM with stratified-bootstrap CIs, probability of improvement over ``mlp``,
performance profiles); ``report.md`` and a self-contained ``report.html``.
"""

from __future__ import annotations

import hashlib
import json
import math
import shutil
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from marl_vlcm.io import atomic_path
from marl_vlcm.jobs import logger_args, run_job
from marl_vlcm.jobs.train_config import LoggerConfig, TrainConfig
from marl_vlcm.precision import resolve_precision

# critic -> its own train overrides; "{checkpoint}" / "{mlp_checkpoint}" are the job's checkpoints
CRITICS: dict[str, list[str]] = {
    "mlp": ["critic=mlp"],  # the learned critic as MAPPO runs it (value normalisation on)
    "mlp-pretrained": ["critic=mlp", "critic.checkpoint={mlp_checkpoint}"],
    # not in the default grid: mlp-pretrained's architecture from scratch, which separates its inputs
    # (observations and steps left) from its pretraining
    "mlp-obs": ["critic=mlp", "critic.inputs=observations"],
    "vlcm-frozen": ["critic=vlcm", "critic.mode=frozen", "algorithm.value_norm=false", "critic.checkpoint={checkpoint}"],
    "vlcm-lora": ["critic=vlcm", "critic.mode=lora", "algorithm.value_norm=false", "critic.checkpoint={checkpoint}"],
}
BASELINE = "mlp"
# runs per task (on every task of a family) below which the rliable aggregates are not computed: a
# bootstrap over fewer seeds gives intervals that mean nothing
MIN_AGGREGATE_RUNS = 3
VALUE_KEYS = {"train/value_ev_mc": "explained variance (MC)", "train/value_spearman_mc": "Spearman (MC)"}
# modules that only report: editing them does not invalidate finished runs
REPORTING = ("jobs/compare.py", "jobs/pipeline.py", "jobs/demo.py", "jobs/plot_sweep.py", "report.py", "stats.py")
# the modules of the train job (the other jobs' modules are out of a run's code scope)
TRAIN_JOB = ("jobs/__init__.py", "jobs/train.py", "jobs/train_config.py")
# the packages of the built-in critics: a run of one never imports the other
CRITIC_PACKAGES = ("mlp", "vlcm")
# world family -> the packages its train runs never import (rware's wrapper reads the offroad package's specs)
OTHER_WORLDS = {"offroad": ("envs/rware/",), "rware": ()}


@dataclass
class CompareTask:
    """One task. ``preset``: the ``marl_vlcm/conf/preset`` file whose settings every run gets;
    ``total_frames`` / ``seeds``: its budget (``None``: the job's ``budgets[<family>]`` / ``seeds``)."""

    name: str = "rware-tiny-2ag"
    env: str = "rware-tiny-2ag"
    split: str = "id"
    overrides: dict[str, Any] = field(default_factory=dict)
    preset: str | None = None
    total_frames: int | None = None
    seeds: list[int] | None = None


def default_tasks() -> list[CompareTask]:
    """The protocol's tasks (the splits under ``marl_vlcm/conf/split``)."""
    offroad, rware = [0, 1, 2, 3, 4], [0, 1, 2]
    return [CompareTask("offroad-3ag-t0", "offroad-3ag", "id", {"terrain_seed": 0}, "offroad", seeds=offroad),
            CompareTask("offroad-3ag-t7", "offroad-3ag", "ood", {"terrain_seed": 7}, "offroad", seeds=offroad),
            CompareTask("offroad-5ag-t7", "offroad-5ag", "ood", {"terrain_seed": 7}, "offroad", seeds=offroad),
            # twice the frames: MAPPO's critic from scratch is still climbing at 614k frames on this task
            CompareTask("offroad-3ag-t7-avoid-rough", "offroad-3ag", "ood", {"terrain_seed": 7, "constraint": "avoid_rough"},
                        "offroad", total_frames=1_228_800, seeds=offroad),
            CompareTask("rware-tiny-2ag", "rware-tiny-2ag", "id", {}, "rware", seeds=rware),
            CompareTask("rware-tiny-4ag", "rware-tiny-4ag", "ood", {}, "rware", seeds=rware)]


@dataclass
class CompareConfig:
    """Attributes:
        checkpoint: the pretrained MA-VLCM (``<pretrain run_dir>/checkpoint``) of the ``vlcm-*`` critics.
        mlp_checkpoint: the ``marl-vlcm pretrain-mlp`` checkpoint of ``mlp-pretrained``.
        tasks: tasks to train on; critics: keys of ``CRITICS`` (``mlp-obs``, not a default: the
            ``mlp-pretrained`` architecture trained from scratch).
        seeds: training seeds of every task (``None``: each task's own).
        budgets: frames per run by world family, for tasks without their own ``total_frames``.
        total_frames / frames_per_batch / num_envs / max_steps: set for every run when not ``None`` (smoke
            tests and the pipeline); ``None`` keeps the task preset's.
        metric: the curve every statistic reads: ``eval/team_return`` (the deterministic policy on
            ``eval_episodes`` full episodes, ``eval_points`` times per run) or ``train/team_return``.
        final_points: the final return is the mean of a run's last ``final_points`` curve points.
        reference_episodes: episodes of the zero-noise expert and of the random policy per task (the
            normalisation: 0 random, 1 expert; the threshold of "frames to 90% of the expert").
        learn_margin: a critic learned on a task when the 95% CI of its final return lies above the random
            policy's return + ``learn_margin`` x (expert - random).
        bootstrap_reps: bootstrap resamples of every CI.
        train_overrides: more ``marl-vlcm train`` overrides for every run.
        logger: the logger settings of every run (wandb off unless ``logger.wandb=true``).
        parallel: runs at a time (each a ``marl-vlcm train`` subprocess; give each a core).
        threads: torch threads of every run (``None``: torch's default); not part of a run's record, so a
            grid can be continued with another ``parallel`` / ``threads``.
        report_only: run nothing; report the finished runs that match their record and list the others (a
            partial grid, e.g. between sittings).
    """

    checkpoint: str | None = None
    mlp_checkpoint: str | None = None
    tasks: list[CompareTask] = field(default_factory=default_tasks)
    critics: list[str] = field(default_factory=lambda: ["mlp", "mlp-pretrained", "vlcm-frozen", "vlcm-lora"])
    seeds: list[int] | None = None
    # RWARE: 20M frames, where the MLP critic's curve has levelled off (``benchmarks/rware_curves.py``)
    budgets: dict[str, int] = field(default_factory=lambda: {"offroad": 614_400, "rware": 20_000_000})
    total_frames: int | None = None
    frames_per_batch: int | None = None
    num_envs: int | None = None
    max_steps: int | None = None
    metric: str = "eval/team_return"
    eval_points: int = 16
    eval_episodes: int = 16
    final_points: int = 1
    reference_episodes: int = 16
    learn_margin: float = 0.05
    bootstrap_reps: int = 2000
    train_overrides: list[str] = field(default_factory=list)
    logger: LoggerConfig = field(default_factory=lambda: LoggerConfig(wandb=False))
    parallel: int = 1
    threads: int | None = None
    report_only: bool = False
    run_dir: str = "runs/compare"
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"preset": None}])


def validate(cfg: CompareConfig) -> None:
    """Fail before any run on a bad critic, a missing checkpoint, a metric without evaluation or a task
    whose budget is unknown."""
    bad = [c for c in cfg.critics if c not in CRITICS]
    if bad:
        raise ValueError(f"critics {bad} are invalid; valid: {', '.join(CRITICS)}")
    if "mlp-pretrained" in cfg.critics and not cfg.mlp_checkpoint:
        raise ValueError("critic mlp-pretrained needs mlp_checkpoint=<marl-vlcm pretrain-mlp run_dir>/checkpoint")
    if cfg.parallel < 1:
        raise ValueError(f"parallel={cfg.parallel} is invalid; valid: a positive number of runs at a time")
    if cfg.metric not in ("eval/team_return", "train/team_return"):
        raise ValueError(f"metric={cfg.metric!r} is invalid; valid: eval/team_return, train/team_return")
    if cfg.metric.startswith("eval/") and cfg.eval_episodes <= 0:
        raise ValueError("metric=eval/team_return needs eval_episodes > 0 (or metric=train/team_return)")
    for task in cfg.tasks:
        frames(cfg, task)
        if task.preset is not None and not preset_path(task.preset).is_file():
            raise ValueError(f"task {task.name}: preset={task.preset!r} is not a file of marl_vlcm/conf/preset")
    names = [t.name for t in cfg.tasks]
    if len(set(names)) != len(names):
        raise ValueError(f"task names must be unique: {names}")
    child = dict(arg.split("=", 1) for arg in cfg.train_overrides if "=" in arg)
    # the runs' precision, checked once here: a warning where bf16 would be emulated, auto resolved
    resolve_precision(child.get("precision", TrainConfig.precision), child.get("device", TrainConfig.device))


# -- the runs ----------------------------------------------------------------------------------------------

def preset_path(name: str) -> Path:
    return Path(__file__).resolve().parents[1] / "conf" / "preset" / f"{name}.yaml"


def preset_settings(name: str | None) -> dict[str, Any]:
    """A preset yaml as flat ``{dotted key: value}`` train overrides."""
    if name is None:
        return {}
    from omegaconf import OmegaConf

    flat: dict[str, Any] = {}

    def walk(node: Any, prefix: str) -> None:
        if isinstance(node, dict):
            for key, value in node.items():
                walk(value, f"{prefix}{key}.")
        else:
            flat[prefix[:-1]] = node

    walk(OmegaConf.to_container(OmegaConf.load(preset_path(name))), "")
    return flat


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


def _value(value: Any) -> str:
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    return json.dumps(value).replace('"', "") if isinstance(value, (list, dict)) else str(value)


def train_args(cfg: CompareConfig, task: CompareTask, critic: str, seed: int, run_dir: Path) -> list[str]:
    """The ``marl-vlcm train`` overrides of one run: the task's preset (``critic.*`` keys for the MLP critics
    only), the job's budget, the critic's own overrides, then ``train_overrides``."""
    if critic not in CRITICS:
        raise ValueError(f"critic {critic!r} is invalid; valid: {', '.join(CRITICS)}")
    settings = {k: v for k, v in preset_settings(task.preset).items()
                if not (k.startswith("critic.") and not critic.startswith("mlp"))}
    settings.update({"logger.wandb": cfg.logger.wandb})
    total = frames(cfg, task)
    settings["total_frames"] = total
    for key, value in (("frames_per_batch", cfg.frames_per_batch), ("env.num_envs", cfg.num_envs),
                       ("env.max_steps", cfg.max_steps)):
        if value is not None:
            settings[key] = value
    if cfg.eval_episodes > 0:
        batch = int(settings.get("frames_per_batch", 6_400))
        settings["eval.every_frames"] = max(1, round(total / max(cfg.eval_points, 1) / batch)) * batch
        settings["eval.episodes"] = cfg.eval_episodes
        settings["eval.video"] = False
    else:
        settings["eval.episodes"] = 0
    own = [a.format(checkpoint=cfg.checkpoint, mlp_checkpoint=cfg.mlp_checkpoint) for a in CRITICS[critic]]
    own = [a for a in own if not a.endswith("=None")]  # vlcm without a checkpoint: an untrained model (smoke tests)
    args = [f"env={task.env}", f"seed={seed}", f"run_dir={run_dir}", *own,
            *[f"{k}={_value(v)}" for k, v in settings.items() if k != "logger.wandb"], *logger_args(cfg.logger)]
    args += [f"+env.overrides.{k}={_value(v)}" for k, v in task.overrides.items()]
    args += [f"threads={cfg.threads}"] if cfg.threads else []
    return args + list(cfg.train_overrides)


def _training_files(package: Path):
    """``(relative path, file)`` of the package's training code: every ``.py`` and ``.yaml`` but the
    reporting modules."""
    for path in sorted(list(package.rglob("*.py")) + list(package.rglob("*.yaml"))):
        relative = path.relative_to(package).as_posix()
        if relative not in REPORTING:
            yield relative, path


def _digest(files) -> str:
    digest = hashlib.sha256()
    for relative, path in files:
        digest.update(relative.encode() + b"\0" + path.read_bytes() + b"\0")
    return digest.hexdigest()


def out_of_scope(relative: str, args: list[str]) -> bool:
    """Whether a package file cannot affect the ``marl-vlcm train`` run of ``args`` (so its code hash leaves
    it out): another job's module, a preset the arguments do not name (``compare`` passes a preset's values
    as arguments), another critic's package, or another world family's (:data:`OTHER_WORLDS`).
    ``tests/test_compare.py`` checks that a train run imports none of them."""
    from marl_vlcm.envs.info import world_family

    named = dict(a.split("=", 1) for a in args if "=" in a and not a.startswith("+"))
    if relative.startswith("jobs/") and relative not in TRAIN_JOB:
        return True
    if relative.startswith("conf/preset/") and relative != f"conf/preset/{named.get('preset')}.yaml":
        return True
    parts, critic = relative.split("/"), named.get("critic", "mlp")  # train's default (a plugin critic keeps all)
    if parts[0] == "critics" and len(parts) > 2 and critic in CRITIC_PACKAGES and parts[1] != critic:
        return parts[2] not in ("__init__.py", "config.py")  # train registers every critic's config
    return any(relative.startswith(p) for p in OTHER_WORLDS.get(world_family(named.get("env", "")), ()))


def code_version() -> dict[str, str]:
    """The package version, the git commit (when in a checkout) and a sha256 of the training code (every
    ``.py`` and preset of the package but the reporting modules)."""
    import subprocess

    import marl_vlcm

    package = Path(marl_vlcm.__file__).resolve().parent
    try:
        commit = subprocess.run(["git", "-C", str(package), "rev-parse", "HEAD"], capture_output=True, text=True,
                                timeout=10).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        commit = ""
    return {"version": marl_vlcm.__version__, "source_sha256": _digest(_training_files(package)),
            "git": commit or "unknown"}


def run_code(args: list[str], code: dict[str, str]) -> dict[str, str]:
    """A run's code version: the package version and a sha256 of the training code in its scope
    (:func:`out_of_scope`), so that editing another critic, world family or job leaves finished runs valid."""
    import marl_vlcm

    package = Path(marl_vlcm.__file__).resolve().parent
    files = [(r, p) for r, p in _training_files(package) if not out_of_scope(r, args)]
    return {"version": code["version"], "scoped_sha256": _digest(files)}


_FINGERPRINTS: dict[str, str] = {}


def checkpoint_fingerprint(path: str | None) -> str | None:
    """sha256 over the files of a checkpoint directory (or of one file), names included."""
    if path is None:
        return None
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    files = [root] if root.is_file() else sorted(p for p in root.rglob("*") if p.is_file())
    key = json.dumps([(str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files])
    if key not in _FINGERPRINTS:
        digest = hashlib.sha256()
        for p in files:
            digest.update(p.relative_to(root).as_posix().encode() + b"\0" if p != root else b"")
            with open(p, "rb") as handle:
                for chunk in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(chunk)
        _FINGERPRINTS[key] = digest.hexdigest()
    return _FINGERPRINTS[key]


def run_record(cfg: CompareConfig, args: list[str], critic: str, code: dict[str, str]) -> dict[str, Any]:
    """What must match for a finished run to be reused: its train arguments (but ``run_dir`` and
    ``threads``), its code version (:func:`run_code`) and the fingerprints of the checkpoints the critic loads."""
    loads = {"vlcm": cfg.checkpoint} if critic.startswith("vlcm") else \
        {"mlp": cfg.mlp_checkpoint} if critic == "mlp-pretrained" else {}
    return {"args": sorted(a for a in args if not a.startswith(("run_dir=", "threads="))),
            "code": run_code(args, code),
            "checkpoints": {k: checkpoint_fingerprint(v) for k, v in loads.items()}}


def read_record(saved: Path, record: dict[str, Any], code: dict[str, str]) -> dict[str, Any] | None:
    """The record saved beside a run (``None``: none). A record that holds the whole package's hash
    (``source_sha256``) made by the code checked out now is rewritten with the run's scoped version."""
    if not saved.is_file():
        return None
    old = json.loads(saved.read_text())
    whole = {"version": code["version"], "source_sha256": code["source_sha256"]}
    if old.get("code") == whole and {**old, "code": record["code"]} == record:
        old["code"] = record["code"]
        with atomic_path(saved) as tmp:
            tmp.write_text(json.dumps(old, indent=1))
    return old


def record_differences(old: dict[str, Any] | None, new: dict[str, Any]) -> list[str]:
    """Why a recorded run is not the one asked for (empty: it is)."""
    if old is None:
        return ["no compare_run.json beside it (made by another tool or an older compare)"]
    reasons = []
    removed, added = sorted(set(old.get("args", [])) - set(new["args"])), sorted(set(new["args"]) - set(old.get("args", [])))
    if removed or added:
        reasons.append(f"train arguments changed (was {removed}, now {added})")
    if old.get("code") != new["code"]:
        reasons.append(f"code changed ({old.get('code')} -> {new['code']})")
    if old.get("checkpoints") != new["checkpoints"]:
        reasons.append(f"checkpoint fingerprints changed ({old.get('checkpoints')} -> {new['checkpoints']})")
    return reasons


def _replayed(record: dict[str, Any] | None) -> dict[str, Any]:
    """The ``replayed`` entry of a record (the code versions it was made by before), as a dict to merge."""
    return {"replayed": record["replayed"]} if record and "replayed" in record else {}


def finished_run(run_dir: Path, record: dict[str, Any], code: dict[str, str], log=None) -> dict[str, Any] | None:
    """The summary of a run finished with a matching record (``None``: not finished, or another run; ``log``
    says so for a finished run whose code alone differs, which ``compare`` would replay)."""
    summary, old = run_dir / "summary.json", read_record(run_dir / "compare_run.json", record, code)
    if not summary.is_file() or old is None:
        return None
    if record_differences(old, record):
        if log is not None and _code_alone_differs(old, record):
            log(f"left out {run_dir}: made by other training code; compare without report_only replays its first "
                "iteration and reuses it if this code reproduces it")
        return None
    return json.loads(summary.read_text())


def _code_alone_differs(old: dict[str, Any], record: dict[str, Any]) -> bool:
    """Whether a recorded run differs from ``record`` in its code version only."""
    return {**old, "code": record["code"]} == {**record, **_replayed(old)}


def replays_exactly(args: list[str], run_dir: Path, log) -> bool:
    """Whether this code, running the first iteration of the finished run of ``args`` again (same seed,
    arguments and checkpoints, in a temporary directory), logs exactly the ``train/*`` metrics (losses,
    entropy, returns, value quality) that the run logged for it: collection, critic and update unchanged."""
    first = json.loads((run_dir / "summary.json").read_text())["curve"][0]
    with tempfile.TemporaryDirectory(prefix="replay-", dir=run_dir.parent) as tmp:
        replay = [a for a in args if not a.startswith(("total_frames=", "run_dir="))]
        replay += [f"total_frames={first['frames']}", f"run_dir={tmp}"]
        run_job("train", replay, Path(tmp) / "summary.json", Path(tmp) / "train.log")
        again = json.loads((Path(tmp) / "summary.json").read_text())["curve"][0]
    differ = [k for k in sorted(first) if k.startswith("train/") and not _same_number(first[k], again.get(k))]
    if differ:
        log(f"replay of {run_dir}'s first iteration differs in {', '.join(differ[:4])}")
    return not differ


def _same_number(a: Any, b: Any) -> bool:
    return a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b))


def run_one(args: list[str], run_dir: Path, record: dict[str, Any], code: dict[str, str], log) -> dict[str, Any]:
    """One ``marl-vlcm train`` run: reused when finished with a matching record (or one whose code alone
    differs, when :func:`replays_exactly`; its record then gets this code, the old one kept under
    ``replayed``), resumed when killed with one, else (re)run from scratch (a mismatching run moved to
    ``<run_dir>.stale``); its summary."""
    summary, saved = run_dir / "summary.json", run_dir / "compare_run.json"
    old = read_record(saved, record, code)
    if run_dir.exists():
        reasons = record_differences(old, record)
        if reasons and summary.is_file() and old is not None and _code_alone_differs(old, record) \
                and replays_exactly(args, run_dir, log):
            log(f"reuse {run_dir}: made by other training code ({old['code']}), whose first iteration this code "
                "replays exactly")
            with atomic_path(saved) as tmp:
                history = _replayed(old).get("replayed", []) + [{"code": old["code"], "on": time.strftime("%Y-%m-%d")}]
                tmp.write_text(json.dumps({**record, "replayed": history}, indent=1))
            reasons = []
        if not reasons and summary.is_file():
            log(f"reuse {run_dir}: finished with the same arguments, code and checkpoints")
            return json.loads(summary.read_text())
        if reasons:
            stale = run_dir.with_name(run_dir.name + ".stale")
            log(f"rerun {run_dir}: " + "; ".join(reasons) + f" (the old run moved to {stale})")
            shutil.rmtree(stale, ignore_errors=True)
            run_dir.rename(stale)
        elif (run_dir / "checkpoint.pt").is_file():
            log(f"resume {run_dir}: unfinished, same arguments, code and checkpoints")
            args = [*args, "resume=true"]
    run_dir.mkdir(parents=True, exist_ok=True)
    with atomic_path(saved) as tmp:
        tmp.write_text(json.dumps(record, indent=1))
    run_job("train", args, summary, run_dir / "train.log")
    return json.loads(summary.read_text())


# -- references: the random policy and the zero-noise expert ---------------------------------------------

def reference_returns(task: CompareTask, max_steps: int | None, episodes: int, cache: Path) -> dict[str, float | None]:
    """Mean undiscounted team return (sum over steps of the mean per-agent reward, as MAPPO's
    ``team_return``) of the zero-noise scripted expert and of the random policy, over ``episodes`` seeded
    episodes (seeds 10,000 + k) of the task's world; ``None`` for a world without a scripted expert."""
    from marl_vlcm.envs import ExpertKnobs, make, make_expert, names

    if task.env not in names() or episodes <= 0:
        return {"expert": None, "random": None}
    key = json.dumps([task.env, task.overrides, max_steps, episodes], sort_keys=True)
    known = json.loads(cache.read_text()) if cache.is_file() else {}
    if key in known:
        return known[key]
    overrides = {**task.overrides, **({} if max_steps is None else {"max_steps": max_steps})}
    out: dict[str, float | None] = {}
    for name, knobs in (("expert", ExpertKnobs()), ("random", ExpertKnobs(epsilon=1.0))):
        returns = []
        for k in range(episodes):
            env = make(task.env, **overrides)
            expert = make_expert(env, knobs, 10_000 + k)
            env.reset(seed=10_000 + k)
            expert.reset(10_000 + k)
            total = 0.0
            while env.agents:
                _, rewards, _, _, _ = env.step(expert.act())
                total += float(np.mean(list(rewards.values())))
            returns.append(total)
        out[name] = float(np.mean(returns))
    known[key] = out
    with atomic_path(cache) as tmp:
        tmp.write_text(json.dumps(known, indent=1))
    return out


# -- statistics and the report ---------------------------------------------------------------------------

def _ci_text(interval, digits: int = 2) -> str:
    return "n/a" if not np.isfinite(interval.value) else interval.text(digits)


def task_statistics(cfg: CompareConfig, task: CompareTask, runs: dict[str, list[dict]],
                    refs: dict[str, float | None]) -> dict[str, Any]:
    """Per critic: final return, AUC, frames to 90% of the expert and the value quality (CIs over seeds);
    the curves with bands; the verdict."""
    from marl_vlcm import stats

    expert, random = refs["expert"], refs["random"]
    threshold = None  # 90% of the expert's return (of its margin over random when it is not positive)
    if expert is not None and random is not None and expert > random:
        threshold = 0.9 * expert if expert > 0 else random + 0.9 * (expert - random)
    entry: dict[str, Any] = {"split": task.split, "env": task.env, "overrides": task.overrides, "references": refs,
                             "threshold_90": threshold, "critics": {}, "curves": {}}
    finals: dict[str, list[float]] = {}
    for critic, summaries in runs.items():
        curves = [s["curve"] for s in summaries]
        x, values = stats.curve_matrix(curves, cfg.metric)
        final = np.nanmean(values[:, -cfg.final_points:], 1) if values.shape[1] else np.full(len(curves), np.nan)
        auc = stats.area_under_curve(x, values) if values.shape[1] else np.full(len(curves), np.nan)
        reach = stats.frames_to(x, values, threshold) if threshold is not None else [None] * len(curves)
        quality = {}
        for key in VALUE_KEYS:
            per_seed = [np.nanmean([p[key] for p in c if key in p and np.isfinite(p[key])] or [np.nan]) for c in curves]
            quality[key] = {"per_seed": [float(v) for v in per_seed],
                            **asdict(stats.bootstrap_mean(np.asarray(per_seed), cfg.bootstrap_reps))}
        finals[critic] = [float(v) for v in final]
        entry["critics"][critic] = {
            "seeds": [s["seed"] for s in summaries], "final": finals[critic],
            "final_ci": asdict(stats.bootstrap_mean(final, cfg.bootstrap_reps)),
            "auc": [float(v) for v in auc], "auc_ci": asdict(stats.bootstrap_mean(auc, cfg.bootstrap_reps)),
            "frames_to_90": reach, "value_quality": quality, "wall_s": [s["wall_s"] for s in summaries]}
        entry["curves"][critic] = {}
        for key in (cfg.metric, *VALUE_KEYS):
            fx, fv = stats.curve_matrix(curves, key)
            band = stats.bootstrap_mean(fv, cfg.bootstrap_reps) if fv.shape[1] else None
            entry["curves"][critic][key] = {"frames": fx.tolist(), "mean": np.atleast_1d(band.value).tolist() if band else [],
                                            "low": np.atleast_1d(band.low).tolist() if band else [],
                                            "high": np.atleast_1d(band.high).tolist() if band else [],
                                            "n": len(curves)}
    margin = cfg.learn_margin * (expert - random) if expert is not None and random is not None and expert > random else 0.0
    result = stats.verdict(finals, chance=random, margin=margin, reps=cfg.bootstrap_reps)
    entry["verdict"] = asdict(result)
    return entry


def aggregate(cfg: CompareConfig, tasks: list[CompareTask], results: dict[str, Any], root: Path) -> dict[str, Any]:
    """Per world family: rliable IQM of the normalised final return and AUC, probability of improvement over
    ``mlp`` and a performance-profile plot (tasks without references are left out)."""
    from marl_vlcm import stats
    from marl_vlcm.envs.info import world_family

    out: dict[str, Any] = {}
    families: dict[str, list[CompareTask]] = {}
    for task in tasks:
        families.setdefault(world_family(task.env), []).append(task)
    for family, members in families.items():
        usable = [t for t in members if results[t.name]["references"]["expert"] is not None
                  and np.isfinite(stats.normalise(np.zeros(1), results[t.name]["references"]["random"],
                                                  results[t.name]["references"]["expert"])).all()]
        if not usable:
            out[family] = {"note": "no task with an expert better than the random policy: nothing to normalise"}
            continue
        # the critics with enough runs on every task (in a partial grid, the others wait)
        critics = [c for c in cfg.critics if all(len(results[t.name]["critics"].get(c, {}).get("final", []))
                                                  >= MIN_AGGREGATE_RUNS for t in usable)]
        if not critics:
            out[family] = {"note": f"no critic has {MIN_AGGREGATE_RUNS} runs on every task of this family yet"}
            continue
        runs = min(len(results[t.name]["critics"][c]["final"]) for t in usable for c in critics)
        entry: dict[str, Any] = {"tasks": [t.name for t in usable], "critics": critics, "runs": runs}
        for measure in ("final", "auc"):
            scores = {c: np.stack([stats.normalise(np.asarray(results[t.name]["critics"][c][measure][:runs]),
                                                   results[t.name]["references"]["random"],
                                                   results[t.name]["references"]["expert"]) for t in usable], 1)
                      for c in critics}
            entry[measure] = {"scores": {c: v.tolist() for c, v in scores.items()}}
            entry[measure]["iqm"] = {c: asdict(v) for c, v in stats.aggregate_iqm(scores, cfg.bootstrap_reps).items()}
            if BASELINE in scores:
                improvement = stats.probability_of_improvement(scores, BASELINE, cfg.bootstrap_reps)
                entry[measure]["probability_of_improvement"] = {c: asdict(v) for c, v in improvement.items()}
            if measure == "final":
                path = stats.plot_performance_profiles(scores, root / f"profiles_{family}.png",
                                                       reps=min(cfg.bootstrap_reps, 1000))
                entry["profiles_plot"] = path.name
        out[family] = entry
    return out


def _improvement_text(p: dict[str, float]) -> str:
    if p["low"] > 0.5:
        return "better than mlp (CI above 0.5)"
    if p["high"] < 0.5:
        return "worse than mlp (CI below 0.5)"
    return "no difference shown (CI includes 0.5)"


def report(cfg: CompareConfig, tasks: list[CompareTask], results: dict[str, Any], aggregates: dict[str, Any],
           pending: list[str] = ()) -> str:
    """``report.md``: protocol, references, per-task table and who won, aggregates, plots; a partial grid
    (``pending`` runs) says so first."""
    from marl_vlcm.stats import Interval

    lines = ["# Critic comparison", "",
             f"MAPPO with each critic on each task, the same frames and hyperparameters for every critic but the critic's "
             f"own (the VLCM critics run without value normalisation, which they refuse). Scores read `{cfg.metric}`"
             + (f" (the deterministic policy on {cfg.eval_episodes} episodes, {cfg.eval_points} times per run)"
                if cfg.metric.startswith("eval/") else " (episodes that ended in each training batch)")
             + f"; final return: the mean of each run's last {cfg.final_points} point(s). Brackets: 95% bootstrap CIs "
             "over seeds. AUC: the mean return over training (area under the curve / frames). Frames to 90%: the first "
             "point at or above 90% of the zero-noise expert's return (mean over the seeds that reach it). Value quality: "
             "the critic's explained variance and Spearman against the discounted returns MAPPO's own rollouts realised "
             "(episodes ending within a batch; unfinished tails excluded), averaged over training.", "",
             "| task | split | world | seeds | frames | random policy | zero-noise expert |", "|---|---|---|---|---|---|---|"]
    if pending:
        planned = {t.name: len(task_seeds(cfg, t)) for t in cfg.tasks}
        done = {(t, c): len(r["seeds"]) for t, entry in results.items() for c, r in entry["critics"].items()}
        lines[2:2] = [f"**Partial grid**: {len(pending)} runs not finished yet; every figure below is of the finished "
                      "runs only (finished / planned seeds per task and critic below). The same command without "
                      "`report_only=true` continues the grid.", "",
                      "| task | " + " | ".join(cfg.critics) + " |", "|---|" + "---|" * len(cfg.critics),
                      *[f"| {t.name} | " + " | ".join(f"{done.get((t.name, c), 0)} / {planned[t.name]}"
                                                      for c in cfg.critics) + " |" for t in cfg.tasks], ""]
    for task in tasks:
        refs = results[task.name]["references"]
        fmt = lambda v: "n/a" if v is None else f"{v:.2f}"  # noqa: E731
        lines.append(f"| {task.name} | {task.split.upper()} | {task.env} {task.overrides or ''} | "
                     f"{len(task_seeds(cfg, task))} | {frames(cfg, task):,} | {fmt(refs['random'])} | {fmt(refs['expert'])} |")
    lines += ["", "## Results per task", "",
              "| task | critic | seeds | final return | AUC | frames to 90% of expert | EV (MC) | Spearman (MC) | "
              "wall-clock (s) |", "|---|---|---|---|---|---|---|---|---|"]
    for task in tasks:
        for critic, c in results[task.name]["critics"].items():
            reached = [r for r in c["frames_to_90"] if r is not None]
            reach = f"{np.mean(reached):,.0f} ({len(reached)}/{len(c['frames_to_90'])})" if reached else \
                f"never (0/{len(c['frames_to_90'])})"
            ev, rho = (Interval(**{k: c["value_quality"][key][k] for k in ("value", "low", "high")}) for key in VALUE_KEYS)
            lines.append(f"| {task.name} | {critic} | {len(c['seeds'])} | {_ci_text(Interval(**c['final_ci']))} "
                         f"| {_ci_text(Interval(**c['auc_ci']))} "
                         f"| {reach} | {_ci_text(ev)} | {_ci_text(rho)} | {np.mean(c['wall_s']):.0f} |")
    lines += ["", "## Who won", "",
              "Per task, on the final return: a winner only where the 95% CI of its lead over the runner-up excludes "
              f"0; nobody where no critic's CI lies above the random policy's return + {cfg.learn_margin:.0%} of the "
              "expert's margin over it.", ""]
    lines += [f"- **{t.name}** ({t.split.upper()}): {results[t.name]['verdict']['text']}" for t in tasks]
    lines += ["", "## Across tasks (rliable)", "",
              "Normalised score: (return - random) / (expert - random). IQM: interquartile mean over runs x tasks, with "
              "stratified-bootstrap 95% CIs; P(X > mlp): probability of improvement (Agarwal et al., 2021).", ""]
    for family, entry in aggregates.items():
        lines.append(f"### {family}")
        lines.append("")
        if "note" in entry:
            lines += [entry["note"], ""]
            continue
        waiting = [c for c in cfg.critics if c not in entry["critics"]]
        lines += [f"Tasks: {', '.join(entry['tasks'])}; the first {entry['runs']} runs per task of each critic."
                  + (f" Not yet here ({MIN_AGGREGATE_RUNS} runs on every task needed): {', '.join(waiting)}."
                     if waiting else ""), ""]
        lines += ["| critic | IQM final | IQM AUC | P(X > mlp) final | P(X > mlp) AUC |", "|---|---|---|---|---|"]
        for critic in entry["critics"]:
            cells = [Interval(**entry[m]["iqm"][critic]).text() for m in ("final", "auc")]
            for m in ("final", "auc"):
                p = entry[m].get("probability_of_improvement", {}).get(critic)
                cells.append(Interval(**p).text() if p else "-")
            lines.append(f"| {critic} | " + " | ".join(cells) + " |")
        lines.append("")
        for critic, p in entry["final"].get("probability_of_improvement", {}).items():
            lines.append(f"- {critic}: P(X > mlp) = {Interval(**p).text()}: {_improvement_text(p)}")
        if "profiles_plot" in entry:
            lines += ["", f"![performance profiles {family}]({entry['profiles_plot']})", ""]
    lines += ["", "## Learning curves and value quality", ""]
    lines += [f"![{t.name}]({t.name}.png)" + "\n" for t in tasks]
    return "\n".join(lines) + "\n"


def run(cfg: CompareConfig) -> dict[str, Any]:
    from marl_vlcm.plots import plot_bands
    from marl_vlcm.report import write_reports

    validate(cfg)
    root = Path(cfg.run_dir)
    root.mkdir(parents=True, exist_ok=True)

    def log(message: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}"
        tqdm.write(line)
        with open(root / "compare.log", "a") as handle:
            handle.write(line + "\n")

    code = code_version()
    log(f"compare: code {code}")
    jobs = [(t, c, s) for t in cfg.tasks for c in cfg.critics for s in task_seeds(cfg, t)]
    summaries: dict[tuple[str, str, int], dict | None] = {}
    failed = threading.Event()  # set by a failed run: the runs not started yet are skipped

    def one(job: tuple[CompareTask, str, int]) -> dict | None:
        if failed.is_set():
            return None
        task, critic, seed = job
        run_dir = root / task.name / critic / f"seed{seed}"
        args = train_args(cfg, task, critic, seed, run_dir)
        record = run_record(cfg, args, critic, code)
        try:
            return finished_run(run_dir, record, code, log) if cfg.report_only else run_one(args, run_dir, record, code, log)
        except BaseException:
            failed.set()
            raise

    with ThreadPoolExecutor(max_workers=cfg.parallel) as pool, \
            tqdm(total=len(jobs), desc="compare", unit="run", dynamic_ncols=True) as bar:
        futures = {pool.submit(one, job): job for job in jobs}  # each run is a subprocess: threads suffice
        try:
            for future in as_completed(futures):
                task, critic, seed = futures[future]
                summaries[(task.name, critic, seed)] = future.result()
                bar.set_postfix_str(f"{task.name}/{critic}/seed{seed}")
                bar.update()
        except BaseException:  # a failed or interrupted run: start no other (the running ones finish)
            failed.set()
            raise
    pending = [f"{t.name}/{c}/seed{s}" for t, c, s in jobs if summaries[(t.name, c, s)] is None]
    runs: dict[str, dict[str, list[dict]]] = {
        t.name: {c: [summaries[(t.name, c, s)] for s in task_seeds(cfg, t) if summaries[(t.name, c, s)] is not None]
                 for c in cfg.critics} for t in cfg.tasks}
    runs = {t: {c: r for c, r in critics.items() if r} for t, critics in runs.items()}
    tasks = [t for t in cfg.tasks if runs[t.name]]
    if not tasks:
        raise SystemExit(f"report_only: no run of this grid is finished yet in {root}")
    if pending:
        log(f"report of a partial grid: {len(jobs) - len(pending)} of {len(jobs)} runs finished")
    results: dict[str, Any] = {"config": {k: v for k, v in asdict(cfg).items() if k != "defaults"}, "code": code,
                               "pending_runs": pending, "tasks": {}}
    for task in tasks:
        refs = reference_returns(task, cfg.max_steps, cfg.reference_episodes, root / "references.json")
        entry = task_statistics(cfg, task, runs[task.name], refs)
        results["tasks"][task.name] = entry
        panels = [(label, {c: tuple(np.asarray(entry["curves"][c][key][f]) for f in ("frames", "mean", "low", "high"))
                           + (entry["curves"][c][key]["n"],) for c in entry["curves"]})
                  for key, label in ((cfg.metric, cfg.metric.replace("/", " ")), *VALUE_KEYS.items())]
        plot_bands(panels, root / f"{task.name}.png", f"{task.name} ({task.split.upper()})", refs)
    results["aggregate"] = aggregate(cfg, tasks, results["tasks"], root)
    text = report(cfg, tasks, results["tasks"], results["aggregate"], pending)
    write_reports(root, text, "marl-vlcm critic comparison")
    with atomic_path(root / "results.json") as tmp:
        tmp.write_text(json.dumps(results, indent=1, default=str))
    print(text)
    return results


def register_configs() -> None:
    """Store :class:`CompareConfig` as Hydra's ``compare`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="compare", node=CompareConfig)
