"""``marl-vlcm keep-runs src=SRC dst=DST``: copy what the readers of a long benchmark's run folders read into a
folder tracked by git.

The top-level ``runs/`` is not tracked, so a long grid that spans sittings keeps its run folders in
``benchmarks/runs/`` (benchmarks/README.md, "Run folders of the long benchmarks"). For each run folder under
``SRC`` (a folder holding a ``summary.json``, ``trainer_state.pt`` or ``checkpoint.pt``, not inside another run
folder):

* a **finished** run (every ``done`` file exists) keeps only those files of :data:`FINISHED` that it has
  and that a report or a reuse reads (``skip=[FILE,...]``: those that no reader of this grid reads):

  - ``summary.json``: the statistics of ``compare`` and ``plot-sweep`` (its curve), ``critic-protocol``
    (steps, train time), and the grid runner's done file (:mod:`marl_vlcm.experiments.grid`);
  - ``config.yaml``: ``plot-sweep``'s grouping of train runs by their settings;
  - the run record (``protocol.json``, ``compare_run.json``, ``grid_run.json``): the grid runner's reuse rule;
  - ``evaluation/evaluation.json``: ``critic-protocol``'s figures, the done file of its evaluation step and
    of ``language-ablations``'s;
  - ``evaluation/predictions.csv``: ``critic-protocol``, ``protocol-variants`` and
    ``pretrain-budget`` (their paired, episode-bootstrapped figures);
  - ``evaluation/prompt_swap.csv``: ``language-report``;
  - the CSV logs ``csv/scalars/<KEY>.csv`` of ``logs`` (default ``time/s_per_step``, which
    ``critic-protocol`` reads for every step's time across resumes);

  the large tables (:data:`COMPRESSED`) are kept gzipped, a summary is written compactly and a pretraining
  summary's per-step ``history`` (a log) at every :data:`HISTORY_EVERY`-th step; and
  not its logs (``*.log``), plots (``*.png``), other CSV logs, ``overrides.yaml``, ``evaluation/table.md`` or
  ``evaluation/config.yaml``, nor its resume state (``checkpoint.pt``, ``trainer_state.pt``), nor its model
  (``checkpoint/``) unless a grid loads it: ``models=[GLOB,...]`` keeps the models of every run (``models=[]``)
  or of the runs whose path under ``SRC`` matches a pattern, ``loaded_by=[DIR]`` those that the grid records under
  ``DIR`` load (the ``critic.checkpoint=`` of their arguments; e.g. ``benchmarks/runs/compare-paper``); a
  kept model folder is kept whole (the records' checkpoint fingerprints cover its files);
* an **unfinished** run keeps every file but those of :data:`NOT_READ` (logs, plots, ``overrides.yaml``): its
  latest resume state, its model and the CSV logs its resume continues, so the grid's command resumes it.

A grid's ``references.json`` at the top of ``SRC`` (the reference returns ``compare`` and ``rware-curves``
cache there) is kept too. Stage checkpoints (``checkpoints/``) are never kept. Run records are written with the
checkout's paths as ``<checkout>/...`` (``marl_vlcm.experiments.grid.portable``), so a clone at another path reuses the
finished runs. A finished run's files in ``DST`` that the rules do not keep (left by an earlier copy, its
resume state included) are removed. Files are written atomically. To continue from a fresh clone, copy ``DST``
back to ``SRC`` (``cp -r DST/. SRC/``) and run the grid's command.

``marl-vlcm keep-runs src=runs/critic_protocol/runs-causal dst=benchmarks/runs/critic_protocol/runs-causal
done=[summary.json,evaluation/evaluation.json] loaded_by=[benchmarks/runs/compare-paper]``
"""

from __future__ import annotations

import fnmatch
import gzip
import json
import os
import shutil
import sys
from dataclasses import dataclass, field
from pathlib import Path

from omegaconf import MISSING

from marl_vlcm.experiments.grid import CHECKOUT, portable

RESUME_STATE = ("checkpoint.pt", "trainer_state.pt")
RECORDS = ("protocol.json", "compare_run.json", "grid_run.json")
MODEL = "checkpoint"
STAGES = "checkpoints"
MARKERS = ("summary.json", *RESUME_STATE)
# what a finished run keeps (relative to its folder; module docstring: who reads each)
FINISHED = ("summary.json", "config.yaml", *RECORDS, "evaluation/evaluation.json", "evaluation/predictions.csv",
            "evaluation/prompt_swap.csv")
# the CSV logs (``csv/scalars/<key>.csv``) a finished run keeps by default: critic-protocol's step times
LOGS = ("time/s_per_step",)
# tables a finished run keeps compressed (``<name>.gz``; their readers read either form, marl_vlcm.io.read_text)
COMPRESSED = ("predictions.csv", "prompt_swap.csv")
HISTORY_EVERY = 25
# files at the top of a grid's folder, outside its runs, that a report reads
ROOT_FILES = ("references.json",)
# what no reader of a run reads, finished or not (its resume included): logs, plots, the CLI's overrides.yaml
NOT_READ = ("*.log", "*.png", "*.gif", "overrides.yaml")


def run_folders(src: Path) -> list[Path]:
    """The run folders under ``src``, outermost only, sorted."""
    found = sorted({p.parent for marker in MARKERS for p in src.rglob(marker)})
    return [run for run in found if not any(other in run.parents for other in found)]


def keeps(relative: Path, finished: bool, model: bool, logs: tuple[str, ...] = LOGS,
          skip: tuple[str, ...] = ()) -> bool:
    """Whether a run keeps its file ``relative`` (module docstring; ``skip``: files of :data:`FINISHED` that
    no reader of this grid reads)."""
    parts = relative.parts
    if parts[0] == STAGES or any(part.startswith(".") for part in parts) \
            or any(fnmatch.fnmatch(relative.name, pattern) for pattern in NOT_READ):
        return False
    if not finished:
        return True
    if parts[0] == MODEL:
        return model
    name = relative.as_posix().removesuffix(".gz") if relative.name.removesuffix(".gz") in COMPRESSED \
        else relative.as_posix()
    return name not in skip and (name in FINISHED or name in {f"csv/scalars/{key}.csv" for key in logs})


def kept_files(run: Path, finished: bool, model: bool, logs: tuple[str, ...] = LOGS,
               skip: tuple[str, ...] = ()) -> list[Path]:
    """The files of ``run`` to keep (relative to it)."""
    return [path.relative_to(run) for path in sorted(run.rglob("*"))
            if path.is_file() and keeps(path.relative_to(run), finished, model, logs, skip)]


def checkpoint_path(value: str) -> Path:
    """A ``critic.checkpoint=`` value of a record as an absolute path (``<checkout>/`` and relative paths: in
    the checkout, where the grids run)."""
    path = Path(value.replace(f"<checkout>{os.sep}", f"{CHECKOUT}{os.sep}"))
    return (path if path.is_absolute() else CHECKOUT / path).resolve()


def loaded_models(dirs: list[Path]) -> set[Path]:
    """The checkpoint folders that the run records under ``dirs`` load: their resolved config's
    ``critic.checkpoint`` (or, in records of train arguments, ``critic.checkpoint=``)."""
    out = set()
    for directory in dirs:
        for name in RECORDS:
            for record in sorted(Path(directory).rglob(name)):
                saved = json.loads(record.read_text())
                critic = (saved.get("config") or {}).get("critic") or {}
                given = [critic.get("checkpoint")] if isinstance(critic, dict) else []
                given += [a.split("=", 1)[1] for a in saved.get("args") or []
                          if isinstance(a, str) and a.startswith("critic.checkpoint=")]
                out |= {checkpoint_path(value) for value in given if value}
    return out


def is_json(path: Path) -> bool:
    """Whether ``path`` holds valid JSON (a garbled summary is copied as it is, for the grid to report)."""
    try:
        json.loads(path.read_text())
    except (ValueError, UnicodeDecodeError):
        return False
    return True


def thinned(summary: dict) -> dict:
    """A finished pretraining run's summary with its per-step ``history`` (a log no reader reads) kept at
    every :data:`HISTORY_EVERY`-th step, the first and the last; other summaries as they are."""
    history = summary.get("history")
    if not isinstance(history, list) or len(history) <= 8 * HISTORY_EVERY:
        return summary
    last = len(history) - 1
    kept = [row for i, row in enumerate(history) if i in (0, last) or (i + 1) % HISTORY_EVERY == 0]
    return {**summary, "history": kept, "history_every": HISTORY_EVERY}


def keep(src: Path, dst: Path, done: list[str], models: list[str] | None, loaded: set[Path] = frozenset(),
         logs: tuple[str, ...] = LOGS, skip: tuple[str, ...] = ()) -> dict[str, list[str]]:
    """Copy the kept files of every run folder under ``src`` to ``dst``; ``{"finished", "unfinished"}``.
    ``models``: the patterns of the runs whose model is kept (``[]``: every run; ``None``: none); ``loaded``:
    the model folders a grid loads (kept too)."""
    report: dict[str, list[str]] = {"finished": [], "unfinished": []}
    for name in ROOT_FILES:
        if (src / name).is_file():
            dst.mkdir(parents=True, exist_ok=True)
            tmp = dst / f".{name}.tmp"
            shutil.copy2(src / name, tmp)
            os.replace(tmp, dst / name)
    for run in run_folders(src):
        finished = all((run / file).is_file() for file in done)
        name = str(run.relative_to(src))
        model = (models is not None and (not models or any(fnmatch.fnmatch(name, p) for p in models))
                 or (run / MODEL).resolve() in loaded)
        target = dst / run.relative_to(src)
        for relative in kept_files(run, finished, model, logs, skip):
            out = target / relative
            out.parent.mkdir(parents=True, exist_ok=True)
            tmp = out.with_name(f".{out.name}.tmp")
            if finished and relative.name in COMPRESSED:  # a large table: kept as <name>.gz
                out = out.with_name(out.name + ".gz")
                tmp.write_bytes(gzip.compress((run / relative).read_bytes(), compresslevel=9, mtime=0))
            elif finished and relative.name == "summary.json" and is_json(run / relative):
                tmp.write_text(json.dumps(thinned(json.loads((run / relative).read_text())),
                                          separators=(",", ":")) + "\n")
            elif relative.name in RECORDS and len(relative.parts) == 1:
                tmp.write_text(json.dumps(portable(json.loads((run / relative).read_text())), indent=1))
            else:
                shutil.copy2(run / relative, tmp)
            os.replace(tmp, out)
        if finished and target.is_dir():  # what an earlier copy kept that the rules do not (resume state, logs)
            for path in sorted(target.rglob("*"), reverse=True):
                relative = path.relative_to(target)
                if any(part.startswith(".") for part in relative.parts):
                    continue
                if path.is_file() and not keeps(relative, finished, model, logs, skip):
                    path.unlink()
                elif path.is_dir() and not any(path.iterdir()):
                    path.rmdir()
        report["finished" if finished else "unfinished"].append(name)
    return report


@dataclass
class KeepRunsConfig:
    """What ``marl-vlcm keep-runs`` copies, and where.

    Attributes:
        src: the grid's run folders (e.g. ``runs/compare-paper``).
        dst: the tracked copy (e.g. ``benchmarks/runs/compare-paper``), outside ``src``.
        done: files (relative to a run folder) that all exist once the run is finished.
        models: keep finished runs' ``checkpoint/`` model folders: of the runs whose path under ``src`` matches
            one of these patterns (``[]``: of every run; ``None``: of none but those ``loaded_by`` names).
        loaded_by: keep the ``checkpoint/`` model folders that the grid records under these folders load
            (``critic.checkpoint=``; e.g. ``[benchmarks/runs/compare-paper]``).
        logs: the CSV logs (``csv/scalars/<KEY>.csv``) a finished run keeps (``[]``: none).
        skip: files a finished run keeps by default (:data:`FINISHED`) that no reader of this grid reads (e.g.
            ``evaluation/predictions.csv`` of the language ablations).
    """

    src: str = MISSING
    dst: str = MISSING
    done: list[str] = field(default_factory=lambda: ["summary.json"])
    models: list[str] | None = None
    loaded_by: list[str] = field(default_factory=list)
    logs: list[str] = field(default_factory=lambda: list(LOGS))
    skip: list[str] = field(default_factory=list)


def validate(cfg: KeepRunsConfig) -> None:
    """Refuse a ``src`` that is not a folder, a ``dst`` inside it, a ``loaded_by`` that is not a folder and a
    ``skip`` file that a finished run would not keep anyway, before anything is copied."""
    src, dst = Path(cfg.src), Path(cfg.dst)
    if not src.is_dir():
        raise SystemExit(f"{src} is not a folder")
    if dst.resolve() == src.resolve() or src.resolve() in dst.resolve().parents:
        raise SystemExit(f"dst {dst} is src {src} or inside it; valid: a folder outside it")
    missing = [d for d in cfg.loaded_by if not Path(d).is_dir()]
    if missing:
        raise SystemExit(f"loaded_by {', '.join(missing)}: not a folder; valid: a folder of grid run records")
    wrong = [f for f in cfg.skip if f not in FINISHED]
    if wrong:
        raise ValueError(f"skip={wrong} is invalid; valid: files of {', '.join(FINISHED)}")


def run(cfg: KeepRunsConfig) -> dict[str, list[str]]:
    """Copy the kept files (module docstring); ``{"finished": [...], "unfinished": [...]}`` run paths."""
    validate(cfg)
    src, dst = Path(cfg.src), Path(cfg.dst)
    models = None if cfg.models is None else list(cfg.models)
    report = keep(src, dst, list(cfg.done), models, loaded_models([Path(d) for d in cfg.loaded_by]),
                  tuple(cfg.logs), tuple(cfg.skip))
    print(f"{len(report['finished'])} finished and {len(report['unfinished'])} unfinished runs kept in {dst}"
          + (f"; unfinished: {', '.join(report['unfinished'])}" if report["unfinished"] else ""), file=sys.stderr)
    return report


def register_configs() -> None:
    """Store :class:`KeepRunsConfig` as Hydra's ``keep-runs`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="keep-runs", node=KeepRunsConfig)
