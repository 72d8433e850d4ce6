"""What a run directory holds, the guard a job runs before it writes there, and the lock a job holds on it.

Two rules, checked before anything is written (the CLI's ``config.yaml`` included):

- no job writes into another job's outputs: ``train``, ``pretrain``, ``collect`` and ``compare`` refuse a
  ``run_dir`` that holds what another job wrote (``train`` pointed at a dataset folder, a split's included,
  whose files lie in its world folders; or at an ``evaluate-critic`` run), naming the job and the files; any
  other job writes its ``config.yaml`` there as ``<job>.config.yaml``, leaving the owner's alone;
- a finished or checkpointed ``train`` or ``pretrain`` run is continued only with ``resume=true`` and
  replaced only with ``overwrite=true`` (which removes that run's outputs first); a pretraining without a
  trainer state (``pretrain critic=mlp`` or a plugin critic's: a ``checkpoint/`` folder) is replaced only with
  ``overwrite=true``. ``pretrain-mlp`` is ``pretrain critic=mlp`` under its older name: one job here.

``collect`` and ``compare`` have no ``resume`` flag: a rerun with the same config continues them (their own
checks refuse another config), so a run of theirs is never replaced by a rerun.

:func:`hold_run_dir` is an exclusive lock on a folder (``collect`` holds its ``out_dir`` with it): a second
job of the same kind is refused while the first runs, naming the holder's pid.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Callable, Iterator
from pathlib import Path

# job -> what identifies its outputs at the top of its run_dir (files the job alone writes), and of those
# present, the ones named in an error
_MARKERS: dict[str, tuple[str, ...]] = {
    "train": ("checkpoint.pt",),
    "pretrain": ("trainer_state.pt",),
    "collect": ("collect.json", "manifest.json", "split.json"),
    "compare": ("compare.log", "references.json"),
}
# jobs that own their run_dir: they refuse another job's outputs there
OWNING_JOBS = (*_MARKERS, "pretrain-mlp")
# another name of a job: its outputs are that job's, not another job's
SAME_JOB = {"pretrain-mlp": "pretrain"}
# job -> (the files its state may live in, the file written when it finished); a run holding the state is
# continued only with resume=true (where its state is a resumable one) and replaced only with overwrite=true
_STATE: dict[str, tuple[tuple[str, ...], str]] = {"train": (("checkpoint.pt",), "summary.json"),
                                                  "pretrain": (("trainer_state.pt", "checkpoint"), "summary.json")}
_STATE["pretrain-mlp"] = _STATE["pretrain"]
RESUMABLE = ("train", "pretrain")
RESUMABLE_STATES = ("checkpoint.pt", "trainer_state.pt")  # a pretraining's bare checkpoint/ is not resumed
# job -> what ``overwrite=true`` removes before the job starts again (its logs are restarted by the logger)
_OUTPUTS: dict[str, tuple[str, ...]] = {
    "train": ("checkpoint.pt", "checkpoints", "summary.json", "curve.png", "eval.gif"),
    "pretrain": ("trainer_state.pt", "checkpoint", "summary.json", "losses.png"),
    "pretrain-mlp": ("checkpoint", "summary.json"),
}


def _pretrained_checkpoint(directory: Path) -> list[str]:
    """``checkpoint/`` of a pretraining that keeps no trainer state (``pretrain critic=mlp``, ``pretrain-mlp``, a
    plugin critic's): a plain checkpoint config, which records its training (an MA-VLCM ``checkpoint/`` comes
    with ``trainer_state.pt``)."""
    config = directory / "checkpoint" / "config.json"
    if (directory / "trainer_state.pt").exists() or not config.is_file():
        return []
    try:
        text = json.loads(config.read_text())
    except (OSError, ValueError):
        return []
    return ["checkpoint/"] if isinstance(text, dict) and "training" in text and "format" not in text else []


# what an ``evaluate-critic`` run writes; ``predictions.csv`` is its alone (``evaluate-policy`` writes an
# ``evaluation.json`` too)
_EVALUATE_CRITIC = ("evaluation.json", "predictions.csv", "prompt_swap.csv", "table.md", "values.png")


def _evaluate_critic(directory: Path) -> list[str]:
    """The files of an ``evaluate-critic`` run in ``directory`` (one is there when its ``predictions.csv`` is)."""
    if not (directory / "predictions.csv").is_file():
        return []
    return [name for name in _EVALUATE_CRITIC if (directory / name).exists()]


def _collection(directory: Path) -> list[str]:
    """A collection's files at the top of ``directory`` (a one-world dataset, or a split's ``split.json``)."""
    files = [name for name in _MARKERS["collect"] if (directory / name).exists()]
    return files + (["shard-*.tar"] if any(directory.glob("shard-*.tar")) else [])


def _split(directory: Path) -> list[str]:
    """The collection files in the world folders of a split dataset (``<world>/manifest.json``, ...), finished
    worlds or not."""
    return [f"{world.name}/{name}" for world in sorted(p for p in directory.iterdir() if p.is_dir())
            for name in _collection(world)]


_DETECTORS: dict[str, Callable[[Path], list[str]]] = {
    **{job: (lambda d, names=names: [n for n in names if (d / n).exists()]) for job, names in _MARKERS.items()},
    "collect": lambda d: _collection(d) + _split(d),
    "pretrain": lambda d: [n for n in _MARKERS["pretrain"] if (d / n).exists()] + _pretrained_checkpoint(d),
    "evaluate-critic": _evaluate_critic,  # detected, not owning: it writes into other jobs' folders as a guest
}


def outputs_in(run_dir: str | Path) -> dict[str, list[str]]:
    """``{job: [files]}`` of the jobs whose outputs ``run_dir`` holds (``{}`` for a new or empty folder)."""
    directory = Path(run_dir)
    if not directory.is_dir():
        return {}
    found = {job: detect(directory) for job, detect in _DETECTORS.items()}
    return {job: files for job, files in found.items() if files}


def foreign_outputs(job: str, run_dir: str | Path) -> dict[str, list[str]]:
    """The outputs of jobs other than ``job`` (under any of its names) in ``run_dir``."""
    job = SAME_JOB.get(job, job)
    return {other: files for other, files in outputs_in(run_dir).items() if other != job}


def _describe(found: dict[str, list[str]]) -> str:
    return "; ".join(f"a `marl-vlcm {job}` run ({', '.join(files)})" for job, files in found.items())


def check_run_dir(job: str, run_dir: str | Path, *, resume: bool = False, overwrite: bool = False) -> None:
    """Raise a ``ValueError`` when ``job`` must not start in ``run_dir``: it holds another job's outputs, or
    (``train``, ``pretrain``, ``pretrain-mlp``) a run of this job that neither ``resume=true`` nor
    ``overwrite=true`` asks for.
    Nothing is written or removed here (see :func:`clear_for_overwrite`)."""
    directory = Path(run_dir)
    foreign = foreign_outputs(job, directory)
    if foreign:
        raise ValueError(f"run_dir={directory} holds the outputs of {_describe(foreign)}; `marl-vlcm {job}` "
                         "would write its config and outputs over them: choose another run_dir")
    if resume and overwrite:
        raise ValueError("resume=true and overwrite=true contradict each other: resume continues the run in "
                         f"{directory}, overwrite replaces it; set one")
    if job not in _STATE or resume or overwrite:
        return
    state, finished = _state_file(job, directory), directory / _STATE[job][1]
    if state is not None:
        what = f"a finished `marl-vlcm {job}` run ({finished.name}, {state.name})" if finished.exists() else \
            f"an unfinished `marl-vlcm {job}` run ({state.name}, no {finished.name})"
        resumable = job in RESUMABLE and state.name in RESUMABLE_STATES
        resume_hint = "resume=true to continue it (a finished run: with a larger budget), " if resumable else ""
        raise ValueError(f"run_dir={directory} holds {what}; rerun with {resume_hint}overwrite=true to replace it, "
                         "or choose another run_dir")


def _state_file(job: str, directory: Path) -> Path | None:
    """The file or folder ``job``'s run state lives in, in ``directory`` (``None``: no run): a pretraining's
    ``checkpoint/`` counts where it keeps no trainer state (:func:`_pretrained_checkpoint`)."""
    for name in _STATE[job][0]:
        path = directory / name
        if path.exists() and (name != "checkpoint" or _pretrained_checkpoint(directory)):
            return path
    return None


def clear_for_overwrite(job: str, run_dir: str | Path) -> list[Path]:
    """Remove the outputs of ``job``'s previous run in ``run_dir`` (``overwrite=true``), so that no file of
    the old run can pass for one of the new run; returns what was removed."""
    import shutil

    removed = []
    for name in _OUTPUTS.get(job, ()):
        path = Path(run_dir) / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path)
        elif path.exists() or path.is_symlink():
            path.unlink()
        else:
            continue
        removed.append(path)
    return removed


def config_name(job: str, run_dir: str | Path) -> str:
    """The name the CLI gives the resolved config in ``run_dir``: ``config.yaml``, or ``<job>.config.yaml``
    when ``run_dir`` holds another job's outputs (a ``plot-sweep`` over a ``compare`` folder), whose own
    ``config.yaml`` then stays as it is."""
    if job in OWNING_JOBS or not foreign_outputs(job, run_dir):
        return "config.yaml"
    return f"{job}.config.yaml"


class FolderInUse(RuntimeError):
    """Another process holds the folder's lock (:func:`hold_run_dir`); the message names it and its pid."""


_HELD: dict[Path, list[int]] = {}  # lock file -> [fd, depth] of the locks this process holds


def lock_file(job: str, directory: str | Path) -> Path:
    """The file ``job``'s lock on ``directory`` lives in: ``<directory>/.<job>.lock``."""
    return Path(directory).resolve() / f".{job}.lock"


def holds(job: str, directory: str | Path) -> bool:
    """Whether this process holds ``job``'s lock on ``directory``."""
    return lock_file(job, directory) in _HELD


def _lock(path: Path, job: str, directory: Path, key: str) -> int:
    """An open descriptor of ``path`` holding an exclusive ``flock`` on it, with this pid written in it."""
    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.read(fd, 32).decode(errors="replace").strip() or "not yet written"
            os.close(fd)
            raise FolderInUse(f"{key}={directory} is in use by another `marl-vlcm {job}` (pid {holder}, lock "
                              f"{path}): wait for it to end, or choose another {key}") from None
        try:
            now = os.stat(path)
        except FileNotFoundError:
            now = None
        mine = os.fstat(fd)
        if now is not None and (now.st_dev, now.st_ino) == (mine.st_dev, mine.st_ino):
            os.ftruncate(fd, 0)
            os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
            return fd
        os.close(fd)  # its holder removed it between our open and our lock: lock the file now at ``path``


@contextlib.contextmanager
def hold_run_dir(job: str, directory: str | Path, *, key: str = "run_dir") -> Iterator[Path]:
    """Hold ``job``'s exclusive lock on ``directory`` (created if need be) for the block; yields the lock file.

    The lock is a ``flock`` on ``<directory>/.<job>.lock``, which names the holder's pid: another process
    asking for it is refused at once with :class:`FolderInUse` naming ``key``, the folder and that pid. The
    kernel drops the lock when its process ends, a kill included, so a lock file a dead process left is stale
    and does not block. Re-entrant within a process (the CLI takes it, then the job's ``run``); the lock file is
    removed when the outermost hold ends."""
    path = lock_file(job, directory)
    if path not in _HELD:
        path.parent.mkdir(parents=True, exist_ok=True)
        _HELD[path] = [_lock(path, job, Path(directory), key), 0]
    _HELD[path][1] += 1
    try:
        yield path
    finally:
        _HELD[path][1] -= 1
        if _HELD[path][1] == 0:
            fd = _HELD.pop(path)[0]
            path.unlink(missing_ok=True)  # before the unlock: a process waiting on this file then retries
            os.close(fd)
