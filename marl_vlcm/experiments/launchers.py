"""Where a grid's processes run (:func:`marl_vlcm.experiments.grid.run_grid`): ``local`` subprocesses, Slurm jobs
through submitit (``marl-vlcm[sweeps]``) or tasks on a Ray cluster (``marl-vlcm[distributed]``).

A launcher runs one command (``python -m marl_vlcm.cli <job> ...``) to its end and returns its exit code; its
output is appended to the run's log, which must be on a filesystem the workers share with the grid. The grid
decides, locks, reuses and reports runs as it does locally, so a grid started on one launcher continues on
another. The grid process holds each run's lock while it waits for the run's job: stopping the grid while a
remote job runs releases the lock, so stop the job too before running the grid again.
"""

from __future__ import annotations

import os
import subprocess
from pathlib import Path
from typing import Any, Protocol

LAUNCHERS = ("local", "submitit", "ray")
EXTRAS = {"submitit": ("submitit", "sweeps"), "ray": ("ray", "distributed")}  # launcher -> (module, extra)


def run_command(command: list[str], log: str, env: dict[str, str]) -> int:
    """Run ``command`` with ``env`` set over the worker's environment, its output appended to ``log``; its
    exit code. What a launcher runs on its worker."""
    with open(log, "ab") as handle:
        return subprocess.run(command, stdout=handle, stderr=subprocess.STDOUT, env={**os.environ, **env}).returncode


class Launcher(Protocol):
    """What :func:`marl_vlcm.experiments.grid.run_job` hands a command to when it does not run it itself."""

    def run(self, command: list[str], log: Path, env: dict[str, str]) -> int:
        """Run ``command`` to its end (:func:`run_command`); its exit code."""


class SubmititLauncher:
    """Each process a job of submitit's ``AutoExecutor`` in ``folder`` (its logs and pickles): Slurm where
    ``sbatch`` is found or ``cluster="slurm"``, local processes with ``cluster="local"``; ``parameters`` go to
    ``update_parameters`` (``timeout_min``, ``slurm_partition``, ``cpus_per_task``, ``mem_gb``, ...)."""

    def __init__(self, folder: Path, cluster: str | None = None, **parameters: Any) -> None:
        import submitit

        self.executor = submitit.AutoExecutor(folder=folder, cluster=cluster)
        self.executor.update_parameters(**parameters)

    def run(self, command: list[str], log: Path, env: dict[str, str]) -> int:
        return self.executor.submit(run_command, command, str(log), env).result()


class RayLauncher:
    """Each process a Ray task of ``cpus_per_task`` CPUs on the cluster at ``address`` (``None``: a local
    instance is started, as ``ray.init()`` does, with ``init``'s settings such as ``num_cpus``); a cluster's
    workers need this package and the run folders."""

    def __init__(self, address: str | None = None, cpus_per_task: float = 1, **init: Any) -> None:
        import ray

        if not ray.is_initialized():
            ray.init(address=address, **init)
        self.task = ray.remote(num_cpus=cpus_per_task)(run_command)

    def run(self, command: list[str], log: Path, env: dict[str, str]) -> int:
        import ray

        return ray.get(self.task.remote(command, str(log), env))


def check_launcher(name: str, options: dict[str, Any]) -> None:
    """Refuse, before any work, an unknown launcher, one whose extra is not installed or options it lacks."""
    if name not in LAUNCHERS:
        raise ValueError(f"launcher={name!r} is invalid; valid: {', '.join(LAUNCHERS)}")
    if name == "local" and options:
        raise ValueError(f"launcher=local takes no launcher_options (got {sorted(options)})")
    if name in EXTRAS:
        module, extra = EXTRAS[name]
        try:
            __import__(module)
        except ImportError as exc:
            raise ValueError(f"launcher={name} needs {module}: pip install 'marl-vlcm[{extra}]'") from exc


def make_launcher(name: str, options: dict[str, Any], root: Path) -> Launcher | None:
    """The launcher ``name`` with its ``options`` (submitit's job folder: ``<root>/.submitit`` by default);
    ``None`` for ``local`` (the grid's own subprocesses)."""
    check_launcher(name, options)
    if name == "submitit":
        return SubmititLauncher(**{"folder": root / ".submitit", **options})
    if name == "ray":
        return RayLauncher(**options)
    return None
