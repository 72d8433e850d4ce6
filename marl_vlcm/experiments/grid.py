"""One runner for every grid of ``marl-vlcm`` jobs: ``compare``, ``critic-grid``, ``pipeline`` and the long
benchmark runners (``rware-curves``, ``critic-protocol``).

A grid is a list of :class:`GridRun` handed to :func:`run_grid` (as BenchMARL's ``Benchmark`` drives its
``Experiment`` s). Each run is one folder and one or more :class:`Step` s, each a ``marl-vlcm <job>``
subprocess (its output in a log file, its thread count set by ``OMP_NUM_THREADS``) started from its resolved
config, written once to its folder's ``config.yaml`` (:mod:`marl_vlcm.configs`). The runner decides per
run whether to reuse, resume, rerun or start it, runs ``parallel`` runs at a time, starts no new run after a
failure, and in report-only mode runs nothing.

**The reuse rule** (stated here only; ``docs/reliability.md`` "Run reuse" and the tests follow it).
A run with a record (:attr:`GridRun.record`: what its results depend on but the code, e.g. its jobs'
resolved configs, data and checkpoint fingerprints) keeps it beside its outputs (``<run_dir>/<record_name>``).
The code a run ran is its steps' code records (:mod:`marl_vlcm.provenance`: the ``marl_vlcm`` modules the job
imported, each by a digest of its code, written by the job when it ends, ``code.json`` beside the step's done
file or :attr:`Step.code`); it *shows a change* when a recorded module's code is no module's of the package
today (:func:`marl_vlcm.provenance.code_changes`: a module moved or renamed, its importers updated, shows
none; an edit to a module the run never imported shows none) or when a finished step has no code record (a
run kept from before code records existed). A saved record's ``code`` and ``replayed`` keys (older
versions') are ignored when records are compared, and a key it lacks (a setting added since the run was made)
reads as that setting's default (:attr:`GridRun.defaults`), which is what the run ran.

1. *reused*: every step is finished (its done file holds valid JSON), the saved record equals this one and
   no step's code record shows a change;
2. *reused after a replay*: the same but some code record shows a change, and the run's replay check
   (:attr:`GridRun.replay`: this code runs the start of the run again and compares every metric the
   statistics read) finds no difference; its code records are refreshed to this code's digests
   (:func:`marl_vlcm.provenance.refreshed`; the changed modules listed under ``replayed``);
3. *resumed*: not finished, the saved record equals this one and no finished step's code record shows a
   change; every unfinished step runs again, with ``resume=true`` where its resume marker (a checkpoint)
   exists;
4. *rerun*: anything else (another record, no record, changed code without a replay that reproduces it, a
   garbled done file with nothing to resume from). The old folder is moved to ``<run_dir>.stale<k>``,
   ``k`` the first free number from 1: a stale run is never deleted nor replaced.

A run without a record (``record=None``: e.g. the benchmark runs tracked by git, whose job checks its
own saved config on resume) is reused when finished, resumed when its marker exists, else started.
Report-only mode runs, replays and moves nothing: every finished run with a saved record is reported as it
was made, whatever its code and whether or not its record matches this grid's (the log names each difference,
and :func:`other_records` lists them for the report to state, so every report regenerates from the kept runs
and says what differs); every other run is pending.

A run that runs holds its lock (:func:`run_lock`, a ``flock`` on ``.<folder name>.lock`` beside its folder,
inherited by its job's process) from the decision until its job exits, so a second grid on the same runs
stops with an error naming the run instead of moving, resuming or rerunning it beside the first.

Records are compared and written :func:`portable`: a path inside the checkout is named relative to it, so a
clone elsewhere (a run folder copied from ``benchmarks/runs/``, say) reuses and resumes the same runs.
"""

from __future__ import annotations

import contextlib
import fcntl
import hashlib
import json
import os
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from marl_vlcm.experiments.launchers import Launcher
from marl_vlcm.io import GarbledFileError, atomic_path, read_json

# the model card of a checkpoint folder: rewritten by ``evaluate-critic``, read by no model
MODEL_CARDS = ("README.md",)
# the checkout (the package's parent folder): record paths inside it are written relative to it
CHECKOUT = Path(__file__).resolve().parents[2]


# -- overrides --------------------------------------------------------------------------------------------

def hydra_value(value: Any) -> str:
    """A Python value as a Hydra override value: ``true``/``false``/``null``, lists and dicts in Hydra's
    unquoted syntax (the names and values of this project have no spaces or quotes)."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "null"
    if isinstance(value, (list, tuple, dict)):
        return json.dumps(value).replace('"', "")
    return str(value)


def override(key: str, value: Any) -> str:
    """``key=value`` with :func:`hydra_value`."""
    return f"{key}={hydra_value(value)}"


# -- files ------------------------------------------------------------------------------------------------

def write_json(path: str | os.PathLike, value: Any) -> None:
    """Write ``value`` as JSON to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(value, indent=1, default=str))


def stale_path(run_dir: Path) -> Path:
    """``<run_dir>.stale<k>`` for the first ``k`` from 1 that does not exist."""
    k = 1
    while run_dir.with_name(f"{run_dir.name}.stale{k}").exists():
        k += 1
    return run_dir.with_name(f"{run_dir.name}.stale{k}")


def is_stale(path: Path) -> bool:
    """Whether ``path`` lies in a folder :func:`stale_path` named (``seed0.stale``, ``seed0.stale3``)."""
    return any(".stale" in part for part in Path(path).parts)


def move_to_stale(run_dir: Path) -> Path:
    """Move a run folder aside to its :func:`stale_path` (never deleted); the new path."""
    target = stale_path(run_dir)
    run_dir.rename(target)
    return target


# -- fingerprints -----------------------------------------------------------------------------------------

_FINGERPRINTS: dict[str, str] = {}


def _hash_files(root: Path, files: Sequence[Path]) -> str:
    key = json.dumps([(str(p), p.stat().st_size, p.stat().st_mtime_ns) for p in files])
    if key not in _FINGERPRINTS:
        digest = hashlib.sha256()
        for p in files:
            digest.update((p.relative_to(root).as_posix().encode() + b"\0") if p != root else b"")
            with open(p, "rb") as handle:
                for chunk in iter(lambda: handle.read(1 << 20), b""):
                    digest.update(chunk)
            digest.update(b"\0")
        _FINGERPRINTS[key] = digest.hexdigest()
    return _FINGERPRINTS[key]


def checkpoint_fingerprint(path: str | os.PathLike | None) -> str | None:
    """sha256 of what a checkpoint gives a model: its weights and config (every file of the folder, names
    included, but its model card :data:`MODEL_CARDS` and hidden temp files), or one checkpoint file."""
    if path is None:
        return None
    root = Path(path)
    if not root.exists():
        raise FileNotFoundError(f"checkpoint {path} does not exist")
    files = [root] if root.is_file() else sorted(
        p for p in root.rglob("*") if p.is_file() and p.name not in MODEL_CARDS
        and not any(part.startswith(".") for part in p.relative_to(root).parts))
    return _hash_files(root, files)


def data_fingerprint(dirs: Iterable[str | os.PathLike]) -> dict[str, str]:
    """Per dataset or split folder, sha256 over its ``manifest.json`` files (each lists its shards' sha256s,
    so equal fingerprints mean equal data)."""
    out = {}
    for directory in dirs:
        root = Path(directory)
        manifests = sorted(root.rglob("manifest.json")) if root.is_dir() else []
        if not manifests:
            raise FileNotFoundError(f"data folder {directory} holds no manifest.json (collect it first)")
        out[str(directory)] = _hash_files(root, manifests)
    return out


def _package() -> Path:
    import marl_vlcm

    return Path(marl_vlcm.__file__).resolve().parent


def code_version() -> dict[str, str]:
    """What made a grid's report: the package version, the git commit and a sha256 over the digests of every
    package module (:func:`marl_vlcm.provenance.source_digest`; a run's own code is its code records)."""
    import marl_vlcm
    from marl_vlcm.provenance import source_digest

    return {"version": marl_vlcm.__version__, "source_sha256": source_digest(), "git": git_commit()}


def git_commit() -> str:
    """The git commit of the package's checkout (``unknown`` outside one)."""
    try:
        return subprocess.run(["git", "-C", str(_package()), "rev-parse", "HEAD"], capture_output=True, text=True,
                              timeout=10).stdout.strip() or "unknown"
    except (OSError, subprocess.SubprocessError):
        return "unknown"


# -- child jobs -------------------------------------------------------------------------------------------

def thread_env(threads: int | None) -> dict[str, str]:
    """What a child job's environment sets over its parent's: ``threads`` OpenMP/MKL threads when given."""
    return {"OMP_NUM_THREADS": str(threads), "MKL_NUM_THREADS": str(threads)} if threads else {}


def child_env(threads: int | None) -> dict[str, str]:
    """The environment of a child job: this one's, with ``threads`` OpenMP/MKL threads when given."""
    return {**os.environ, **thread_env(threads)}


def run_job(job: str, args: list[str], log: Path, threads: int | None = None, echo: bool = False, *,
            keep_fds: Sequence[int] = (), launcher: Launcher | None = None) -> None:
    """``marl-vlcm <job> <args>`` in a subprocess (its memory is freed after it), or a job of ``launcher``
    (:mod:`marl_vlcm.experiments.launchers`; ``None``: a local subprocess), its output appended to ``log`` and,
    locally with ``echo``, shown too; a failure raises ``RuntimeError`` naming the log. A local child inherits
    ``keep_fds`` (a run's lock, so it stays held while the child lives)."""
    log.parent.mkdir(parents=True, exist_ok=True)
    command = [sys.executable, "-m", "marl_vlcm.cli", job, *args]
    with open(log, "ab") as handle:
        handle.write(f"\n$ marl-vlcm {job} {' '.join(args)}\n".encode())
        handle.flush()
        if launcher is not None:
            code = launcher.run(command, log, thread_env(threads))
        elif not echo:
            code = subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env=child_env(threads),
                                  pass_fds=tuple(keep_fds)).returncode
        else:
            process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                       env=child_env(threads), pass_fds=tuple(keep_fds))
            while chunk := process.stdout.read1(4096) if process.stdout else b"":
                handle.write(chunk)
                sys.stderr.buffer.write(chunk)
                sys.stderr.flush()
            code = process.wait()
    if code:
        raise RuntimeError(f"marl-vlcm {job} {' '.join(args)} failed ({code}); see {log}")


# -- the grid ---------------------------------------------------------------------------------------------

@dataclass
class Step:
    """One ``marl-vlcm <job>`` of a run: finished when ``done`` holds valid JSON; resumed with
    ``resume=true`` when ``resume_marker`` exists (a checkpoint of a killed run). ``code``: the code record
    its job writes when it ends (default: ``code.json`` beside ``done``). A step with a ``config`` (the job's
    resolved config, a dataclass, and ``choices``, its group choices: :func:`marl_vlcm.configs.compose`) has
    it written once to its run folder's ``config.yaml`` and starts from that file; ``args`` are then empty."""

    job: str
    args: list[str]
    done: Path
    log: Path
    resume_marker: Path | None = None
    code: Path | None = None
    config: Any = None
    choices: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, job: str, config: Any, choices: dict[str, str], done: Path, log: Path,
           resume_marker: Path | None = None) -> Step:
        """The step that runs ``job`` from its resolved ``config`` (whose ``run_dir`` holds it)."""
        return cls(job, [], done, log, resume_marker, config=config, choices=choices)

    def command(self, resume: bool) -> list[str]:
        """The arguments of this step's ``marl-vlcm <job>``: its config file's flags (written here, once) or
        its ``args``, with ``resume=true`` when ``resume``."""
        if self.config is None:
            return [a for a in self.args if not a.startswith("resume=")] + (["resume=true"] if resume else [])
        from marl_vlcm import configs
        from marl_vlcm.run_dir import config_name

        run_dir = Path(self.config.run_dir)
        path = configs.write(run_dir / config_name(self.job, run_dir), self.job, self.config, self.choices)
        return configs.start_flags(path) + (["resume=true"] if resume else [])

    @property
    def code_record(self) -> Path:
        """The path of this step's code record."""
        from marl_vlcm.provenance import CODE_RECORD

        return self.code if self.code is not None else self.done.parent / CODE_RECORD


@dataclass
class GridRun:
    """A run of a grid: ``name`` (shown in logs), its folder, its steps, its record (``None``: none), the
    replay check of rule 2 (differences found; empty: this code reproduces the run), ``defaults``: the
    record of a run with every setting at its default (``None``: none), which fills a saved record's missing
    keys (:func:`with_defaults`), and ``cell``: runs of one cell (one ``train`` config but its seed, each in
    ``<one folder>/seed<seed>``) may train in one process (:func:`run_grid`'s ``seeds_per_process``)."""

    name: str
    run_dir: Path
    steps: list[Step]
    record: dict[str, Any] | None = None
    replay: Callable[[GridRun], list[str]] | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    defaults: dict[str, Any] | None = None
    cell: str | None = None


def with_defaults(old: dict[str, Any] | None, defaults: dict[str, Any] | None) -> dict[str, Any] | None:
    """``old`` with each key it lacks, at any depth, set to its value in ``defaults``: a setting added since a
    run was made reads as its default."""
    if old is None or defaults is None:
        return old
    out = dict(old)
    for key, value in defaults.items():
        if key not in out:
            out[key] = value
        elif isinstance(out[key], dict) and isinstance(value, dict):
            out[key] = with_defaults(out[key], value)
    return out


def _finished(run: GridRun, log: Callable[[str], None]) -> tuple[bool, bool]:
    """``(finished, garbled)``: every done file holds valid JSON; whether some done file does not parse."""
    finished, garbled = True, False
    for step in run.steps:
        if not step.done.is_file():
            finished = False
            continue
        try:
            read_json(step.done)
        except GarbledFileError as error:
            log(f"{run.name}: {error}: the run counts as not finished")
            finished, garbled = False, True
    return finished, garbled


def _saved_record(run: GridRun, record_name: str, log: Callable[[str], None]) -> dict[str, Any] | None:
    path = run.run_dir / record_name
    if not path.is_file():
        return None
    try:
        return read_json(path)
    except GarbledFileError as error:
        log(f"{run.name}: {error}: treated as no record")
        return None


# keys of a saved record that no comparison reads: older versions' code scope and replay history
IGNORED_KEYS = ("code", "replayed")


def record_differences(old: dict[str, Any] | None, new: dict[str, Any], record_name: str = "record") -> list[str]:
    """Why a recorded run is not the one asked for (empty: it is), one reason per differing key."""
    if old is None:
        return [f"no {record_name} beside it (made by another tool or an older version)"]
    reasons = []
    for key in sorted(set(old) | set(new)):
        if key in IGNORED_KEYS or old.get(key) == new.get(key):
            continue
        if key == "args":
            was, now = old.get(key) or [], new.get(key) or []
            reasons.append(f"arguments changed (was {sorted(set(was) - set(now))}, now {sorted(set(now) - set(was))})")
        elif isinstance(old.get(key), dict) and isinstance(new.get(key), dict):
            was, now = _flat(old[key]), _flat(new[key])
            keys = sorted(k for k in set(was) | set(now) if was.get(k) != now.get(k))
            if not keys:
                continue
            reasons.append(f"{key} changed in " + ", ".join(f"{k} ({was.get(k)} -> {now.get(k)})" for k in keys[:4])
                           + (f" and {len(keys) - 4} more" if len(keys) > 4 else ""))
        elif type(old.get(key)) is not type(new.get(key)) and {type(old.get(key)), type(new.get(key))} & {list, dict}:
            reasons.append(f"{key} changed its kind ({type(old.get(key)).__name__} -> {type(new.get(key)).__name__}: "
                           "a record of another version)")
        else:
            reasons.append(f"{key} changed ({old.get(key)} -> {new.get(key)})")
    return reasons


def differing_keys(old: dict[str, Any], new: dict[str, Any]) -> list[str]:
    """The dotted keys in which two records differ (nested dicts flattened; lists, and a key whose value
    changed its kind, compared whole)."""
    out = []
    for key in sorted((set(old) | set(new)) - set(IGNORED_KEYS)):
        was, now = old.get(key, "<absent>"), new.get(key, "<absent>")
        if isinstance(was, dict) and isinstance(now, dict):
            was, now = _flat(was, f"{key}."), _flat(now, f"{key}.")
            out += sorted(k for k in set(was) | set(now) if was.get(k, "<absent>") != now.get(k, "<absent>"))
        elif was != now:
            out.append(key)
    return out


def _flat(values: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested dict as ``{dotted key: leaf}``."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, dict) and value:
            out.update(_flat(value, f"{prefix}{key}."))
        else:
            out[f"{prefix}{key}"] = value
    return out


def code_differences(run: GridRun, steps: Sequence[Step] | None = None) -> list[str]:
    """Where the code that made ``run``'s steps (``steps``: those only) is not this code (empty: it is),
    one entry per step that shows a change (the reuse rule, module docstring): its job and the modules
    whose code changed, or that it has no code record."""
    from marl_vlcm.provenance import code_changes

    out = []
    for step in run.steps if steps is None else steps:
        try:
            changes = code_changes(read_json(step.code_record))
        except (OSError, GarbledFileError):
            out.append(f"{step.job}: no code record ({step.code_record.name}; made by an older version)")
            continue
        if changes:
            out.append(f"{step.job}: {', '.join(changes[:6])}" + (f" and {len(changes) - 6} more"
                                                                   if len(changes) > 6 else ""))
    return out


def refresh_code_records(run: GridRun) -> None:
    """After a replay that reproduced ``run``: its steps' code records get this code's digests
    (:func:`marl_vlcm.provenance.refreshed`), the modules that changed listed under ``replayed``. A step
    without a record takes the one its replay wrote (``run.extra["replay_code"]``, by step), else every
    module of the package (so any later edit shows)."""
    from marl_vlcm.provenance import code_changes, code_record, package_digests, refreshed

    replayed = run.extra.get("replay_code") or []
    for i, step in enumerate(run.steps):
        try:
            old = read_json(step.code_record)
        except (OSError, GarbledFileError):
            old = None
        if old is None:
            new = replayed[i] if i < len(replayed) and replayed[i] else {**code_record(), "modules": package_digests()}
            changed: Any = "no code record"
        else:
            new = refreshed(old)
            changed = {name: old["modules"][name] for name in code_changes(old)}
        history = (old or {}).get("replayed", []) + [{"changed": changed, "on": time.strftime("%Y-%m-%d")}]
        write_json(step.code_record, {**new, "replayed": history})


def portable(value: Any, checkout: Path | None = None) -> Any:
    """``value`` (a record) with the absolute path of ``checkout`` (default :data:`CHECKOUT`) in every string
    replaced by ``<checkout>``, so two clones at different paths write the same record."""
    checkout = checkout or CHECKOUT
    if isinstance(value, str):
        return value.replace(f"{checkout}{os.sep}", f"<checkout>{os.sep}")
    if isinstance(value, dict):
        return {portable(key, checkout): portable(item, checkout) for key, item in value.items()}
    if isinstance(value, (list, tuple)):
        return [portable(item, checkout) for item in value]
    return value


# ``GridRun.extra`` key of a run reported in report-only mode with a record that differs from the grid's: why
OTHER_RECORD = "other_record"


def other_records(runs: Sequence[GridRun]) -> dict[str, list[str]]:
    """The runs a report-only grid reported although their records differ from its own, each with the keys
    that differ (the report states them: its figures are of runs made with those settings)."""
    return {run.name: run.extra[OTHER_RECORD] for run in runs if OTHER_RECORD in run.extra}


def decide(run: GridRun, record_name: str, report_only: bool, log: Callable[[str], None]) -> str:
    """Apply the reuse rule (module docstring) to one run: ``reuse``, ``resume``, ``start`` or (report-only)
    ``pending``; moves a run that is rerun to its stale folder and writes the record of a run that runs."""
    finished, garbled = _finished(run, log)
    record = portable(run.record)
    if record is None:
        if finished:
            log(f"reuse {run.run_dir}: finished")
            return "reuse"
        if report_only:
            return "pending"
        resumable = any(s.resume_marker and s.resume_marker.exists() for s in run.steps)
        if run.run_dir.exists() and garbled and not resumable:
            log(f"rerun {run.run_dir}: nothing to resume from (the old run moved to {move_to_stale(run.run_dir)})")
        run.run_dir.mkdir(parents=True, exist_ok=True)
        return "resume" if resumable else "start"
    old = with_defaults(portable(_saved_record(run, record_name, log)), portable(run.defaults))
    reasons = record_differences(old, record, record_name) if run.run_dir.exists() else []
    if finished and not reasons:
        changed = code_differences(run)
        if not changed:
            log(f"reuse {run.run_dir}: finished, with the same record and code")
            return "reuse"
        if report_only:
            log(f"report {run.run_dir}: finished with the same record, made by other code ({'; '.join(changed)}); "
                "the grid without report-only mode replays or reruns it")
            return "reuse"
        differences = run.replay(run) if run.replay is not None else None
        if differences == []:
            log(f"reuse {run.run_dir}: made by other code ({'; '.join(changed)}), which this code's replay "
                "reproduces")
            refresh_code_records(run)
            write_json(run.run_dir / record_name, {**record, **({"replayed": old["replayed"]}
                                                               if old and "replayed" in old else {})})
            return "reuse"
        reasons = [f"code changed ({'; '.join(changed)}) and "
                   + (f"its replay differs in {', '.join(differences[:6])}" if differences
                      else "no replay check for this run")]
    if report_only:
        if finished and old is not None:  # what is kept is reported, as it was made, and says how it differs
            log(f"report {run.run_dir}: finished, its record differs from this grid's in "
                f"{'; '.join(reasons[:6])}; the grid without report-only mode reruns it")
            run.extra[OTHER_RECORD] = differing_keys(old, record)
            return "reuse"
        return "pending"
    if not finished and not reasons and run.run_dir.exists():
        done = [s for s in run.steps if _step_done(s)]
        if changed := code_differences(run, done) if done else []:
            reasons = [f"its finished steps were made by other code ({'; '.join(changed)})"]
    resumable = any(s.resume_marker and s.resume_marker.exists() and not _step_done(s) for s in run.steps)
    if run.run_dir.exists() and (reasons or (garbled and not resumable)):
        why = "; ".join(reasons) or "a garbled done file and nothing to resume from"
        log(f"rerun {run.run_dir}: {why} (the old run moved to {move_to_stale(run.run_dir)})")
        resumable = False
    elif resumable:
        log(f"resume {run.run_dir}: not finished, with the same record")
    run.run_dir.mkdir(parents=True, exist_ok=True)
    write_json(run.run_dir / record_name, record)
    return "resume" if resumable else "start"


class RunLockedError(RuntimeError):
    """A run's lock is held: another grid (or its job, still running) is running it."""


def lock_path(run_dir: Path) -> Path:
    """The lock file of a run folder: hidden, beside it (so moving the folder to its stale one keeps it)."""
    return run_dir.with_name(f".{run_dir.name}.lock")


@contextlib.contextmanager
def run_lock(run_dir: Path) -> Iterator[int]:
    """Hold the lock of ``run_dir`` (a non-blocking ``flock``; its file holds the holder's pid) and yield its
    file descriptor; a held lock raises :class:`RunLockedError` naming the run and the holder."""
    path = lock_path(run_dir)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 32, 0).decode(errors="replace").strip() or "unknown"
            raise RunLockedError(
                f"{run_dir} is being run by another process (pid {holder}; lock {path}): wait until that grid "
                "and its `marl_vlcm.cli` children exit, or stop them all, then run this grid again") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield fd
    finally:
        os.close(fd)


def _step_done(step: Step) -> bool:
    try:
        read_json(step.done)
        return True
    except (OSError, GarbledFileError):
        return False


def execute(run: GridRun, threads: int | None = None, echo: bool = False, keep_fds: Sequence[int] = (),
            launcher: Launcher | None = None) -> None:
    """Run the unfinished steps of ``run`` in order, each with ``resume=true`` when its marker exists (each
    child inherits ``keep_fds``), as jobs of ``launcher`` (``None``: local subprocesses)."""
    for step in run.steps:
        if _step_done(step):
            continue
        resume = step.resume_marker is not None and step.resume_marker.exists()
        run_job(step.job, step.command(resume), step.log, threads, echo, keep_fds=keep_fds, launcher=launcher)


def execute_together(runs: Sequence[GridRun], resume: bool, threads: int | None = None, echo: bool = False,
                     keep_fds: Sequence[int] = (), launcher: Launcher | None = None) -> None:
    """Train the runs of one cell (:attr:`GridRun.cell`, each a single unfinished ``train`` step) in one
    ``marl-vlcm train seeds=[...]`` process, started from the first run's config file; each run's config file
    is written first, as :func:`execute` writes it. Its output goes to the first run's log, which the others'
    name."""
    steps = [run.steps[0] for run in runs]
    flags = [step.command(False) for step in steps][0]  # writes each run's config file; starts from the first
    seeds = [step.config.seed for step in steps]
    folder = runs[0].run_dir.parent
    args = [*flags, f"seeds=[{','.join(map(str, seeds))}]", f"run_dir={folder}/seed${{seed}}",
            *(["resume=true"] if resume else [])]
    for step in steps[1:]:
        step.log.parent.mkdir(parents=True, exist_ok=True)
        with open(step.log, "a") as handle:
            handle.write(f"\ntrained in one process with seeds {seeds}: see {steps[0].log}\n")
    run_job("train", args, steps[0].log, threads, echo, keep_fds=keep_fds, launcher=launcher)


def _groups(runs: Sequence[GridRun], size: int) -> list[list[GridRun]]:
    """The runs in groups of at most ``size`` runs of one cell (in the grid's order; a run of no cell alone)."""
    cells: dict[str, list[list[GridRun]]] = {}
    out: list[list[GridRun]] = []
    for run in runs:
        if run.cell is None or size == 1:
            out.append([run])
            continue
        chunks = cells.setdefault(run.cell, [])
        if not chunks or len(chunks[-1]) == size:
            chunks.append([])
            out.append(chunks[-1])
        chunks[-1].append(run)
    return out


def _stackable(runs: Sequence[GridRun]) -> bool:
    """Whether these runs (of one cell) can train together: each one ``train`` step from a config, in
    ``<one folder>/seed<its seed>``, with distinct seeds."""
    steps = [run.steps[0] for run in runs]
    return (all(len(run.steps) == 1 and step.job == "train" and step.config is not None
                for run, step in zip(runs, steps))
            and len({run.run_dir.parent for run in runs}) == 1
            and all(run.run_dir.name == f"seed{step.config.seed}" for run, step in zip(runs, steps))
            and len({step.config.seed for step in steps}) == len(steps))


def run_grid(runs: Sequence[GridRun], *, parallel: int = 1, threads: int | None = None, report_only: bool = False,
             record_name: str = "grid_run.json", log: Callable[[str], None] = print, desc: str = "grid",
             echo: bool = False, seeds_per_process: int = 1, launcher: Launcher | None = None) -> dict[str, bool]:
    """Reuse, resume or run every run of a grid (the reuse rule: module docstring), ``parallel`` processes at
    a time, each child with ``threads`` OpenMP threads; a failed run starts no other (the running ones finish)
    and its error is raised, as is a run another process holds (:func:`run_lock`). ``report_only``: run
    nothing and take no lock. ``seeds_per_process``: up to this many runs of one cell that start (or resume)
    train in one process (:func:`execute_together`); each is still decided, locked, reused and resumed on its
    own. ``launcher``: where the processes run (``None``: local subprocesses). Returns ``{name: finished}``."""
    from tqdm import tqdm

    if parallel < 1:
        raise ValueError(f"parallel={parallel} is invalid; valid: a positive number of runs at a time")
    if seeds_per_process < 1:
        raise ValueError(f"seeds_per_process={seeds_per_process} is invalid; valid: a positive number of seeds")
    folders = [r.run_dir.resolve() for r in runs]
    if len(set(folders)) != len(folders) or len({r.name for r in runs}) != len(runs):
        raise ValueError("the runs of a grid need distinct names and folders")
    failed = threading.Event()

    def group(members: list[GridRun]) -> dict[str, bool]:
        if failed.is_set():
            return {run.name: False for run in members}
        try:
            if report_only:
                return {run.name: decide(run, record_name, report_only, log) != "pending" for run in members}
            with contextlib.ExitStack() as held:
                locks = [held.enter_context(run_lock(run.run_dir)) for run in members]
                kinds = [decide(run, record_name, report_only, log) for run in members]
                for kind in ("start", "resume"):
                    todo = [(run, lock) for run, lock, k in zip(members, locks, kinds) if k == kind]
                    if len(todo) > 1 and _stackable([run for run, _ in todo]):
                        execute_together([run for run, _ in todo], kind == "resume", threads,
                                         echo and parallel == 1, keep_fds=[lock for _, lock in todo],
                                         launcher=launcher)
                        continue
                    for run, lock in todo:
                        execute(run, threads, echo and parallel == 1, keep_fds=(lock,), launcher=launcher)
            return {run.name: True for run in members}
        except BaseException:
            failed.set()
            raise

    done: dict[str, bool] = {}
    with ThreadPoolExecutor(max_workers=parallel) as pool, \
            tqdm(total=len(runs), desc=desc, unit="run", dynamic_ncols=True, disable=len(runs) < 2) as bar:
        futures = [pool.submit(group, members) for members in _groups(runs, seeds_per_process)]
        try:  # each group is a subprocess: threads suffice
            for future in as_completed(futures):
                finished = future.result()
                done.update(finished)
                bar.set_postfix_str(next(iter(finished)))
                bar.update(len(finished))
        except BaseException:
            failed.set()
            raise
    return {run.name: done[run.name] for run in runs}


def file_logger(path: Path) -> Callable[[str], None]:
    """A ``log`` for :func:`run_grid`: each line timestamped, shown and appended to ``path``."""
    from tqdm import tqdm

    lock = threading.Lock()

    def log(message: str) -> None:
        line = f"{time.strftime('%Y-%m-%d %H:%M:%S')} {message}"
        with lock:
            tqdm.write(line)
            path.parent.mkdir(parents=True, exist_ok=True)
            with open(path, "a") as handle:
                handle.write(line + "\n")

    return log
