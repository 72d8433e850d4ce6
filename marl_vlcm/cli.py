"""``marl-vlcm <job> [key=value ...]``: each job is a typed config dataclass composed by Hydra.

Overrides use Hydra syntax (``seed=1``, ``env=vmas/balance``, ``-m seed=0,1,2`` for sweeps). Presets
and splits are yaml files shipped in the package (``marl_vlcm/conf/{preset,split}``, Hydra search path
``pkg://marl_vlcm.conf``); ``hydra.searchpath=[file://DIR]`` adds a folder of your own. Every run writes
its resolved config to ``<run_dir>/config.yaml`` and its command-line overrides to ``<run_dir>/overrides.yaml``
(``<job>.config.yaml`` / ``<job>.overrides.yaml`` in a folder holding another job's outputs, see
:mod:`marl_vlcm.run_dir`), after the job's checks: a rejected command writes nothing. That ``config.yaml``
starts the same run again (``marl-vlcm <job> --config-dir <run_dir> --config-name config [resume=true]``,
:mod:`marl_vlcm.configs`); a job started from its own run's file leaves it as it is.
"""

from __future__ import annotations

import contextlib
import importlib
import json
import subprocess
import sys
from pathlib import Path

from marl_vlcm.configs import JOBS, PRESETS
from marl_vlcm.configs import register_job as _register

# jobs whose runs a grid reuses: each writes ``code.json`` (:mod:`marl_vlcm.provenance`) when its run ends
CODE_RECORDED = ("train", "pretrain", "pretrain-mlp", "evaluate-critic")
# jobs whose first bare argument (no ``=``) sets a config key: ``marl-vlcm check-data DIR``.
POSITIONAL: dict[str, str] = {"check-data": "dir", "compare-tables": "results"}


def _usage() -> str:
    return "usage: marl-vlcm <job> [key=value ...]\njobs: " + ", ".join(sorted(JOBS))


# Hydra flags that take a value (``--cfg job``), so that the value travels with its flag.
_VALUE_FLAGS = {"--cfg", "-c", "--package", "-p", "--info", "-i", "--config-path", "-cp", "--config-name", "-cn",
                "--config-dir", "-cd", "--experimental-rerun"}
_INFO_CHOICES = {"all", "config", "defaults", "defaults-tree", "plugins", "searchpath"}


def _split_flags(args: list[str]) -> tuple[list[str], list[str]]:
    """Split Hydra's flags (with their values; argparse wants them first) from the ``key=value`` overrides."""
    flags, overrides, i = [], [], 0
    while i < len(args):
        arg = args[i]
        if arg.startswith("-"):
            flags.append(arg)
            takes_value = arg in _VALUE_FLAGS and "=" not in arg and i + 1 < len(args)
            if takes_value and (arg not in ("--info", "-i") or args[i + 1] in _INFO_CHOICES):
                flags.append(args[i + 1])
                i += 1
        else:
            overrides.append(arg)
        i += 1
    return flags, overrides


_CONFIG_FLAGS = {"--config-dir": "dir", "-cd": "dir", "--config-name": "name", "-cn": "name"}


def _config_file(flags: list[str]) -> Path | None:
    """The config file that Hydra's ``--config-dir DIR --config-name NAME`` flags start the job from."""
    given = {}
    for i, flag in enumerate(flags):
        key, sep, value = flag.partition("=")
        if key in _CONFIG_FLAGS:
            given[_CONFIG_FLAGS[key]] = value if sep else (flags[i + 1] if i + 1 < len(flags) else "")
    if not given.get("dir") or not given.get("name"):
        return None
    return (Path(given["dir"]) / f"{given['name'].removesuffix('.yaml')}.yaml").resolve()


def _task_overrides() -> list[str]:
    """The command's overrides as given (``run_dir=runs/s${seed}`` stays so: reading Hydra's list item by item
    would resolve the interpolation against the job's config)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    return list(OmegaConf.to_container(HydraConfig.get().overrides.task, resolve=False))


def _write_run_files(job: str, node, name: str, started_from: Path | None, several: bool) -> None:
    """A run's ``config.yaml`` (unless it was started from it) and ``overrides.yaml`` (Hydra's own, as on the
    command line; for one of ``several`` seeds' runs, as that seed's own command would have them)."""
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from marl_vlcm import configs
    from marl_vlcm.io import atomic_path

    run_dir = Path(node.run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    if started_from is None or started_from != (run_dir / name).resolve():
        configs.write(run_dir / name, job, node, HydraConfig.get().runtime.choices)
    overrides = _task_overrides()
    if several:
        overrides = [o for o in overrides if not o.lstrip("+~").startswith(("seeds=", "seed="))]
        overrides.append(f"seed={node.seed}")
    with atomic_path(run_dir / name.replace("config.yaml", "overrides.yaml")) as tmp:
        tmp.write_text(OmegaConf.to_yaml(overrides))


def _run(module, job: str, runs: list, job_cfgs: list, started_from: Path | None) -> None:
    """Write the runs' files, then run them: one, or several seeds trained together; record their code."""
    from marl_vlcm.run_dir import config_name

    names = [config_name(job, node.run_dir) for node in runs]  # another job's config.yaml stays as it is
    for node, name in zip(runs, names):
        _write_run_files(job, node, name, started_from, several=len(runs) > 1)
    failed = {}  # of seeds trained together: those that stopped on non-finite values (the others finished)
    if len(runs) > 1:
        failed = module.run_together(job_cfgs)
    else:
        module.run(job_cfgs[0])
    if job in CODE_RECORDED:  # the modules these runs imported, by which a grid decides their reuse
        _record_code([(node, name) for node, name in zip(runs, names) if len(runs) == 1 or node.seed not in failed])
    if failed:
        raise FloatingPointError("; ".join(f"seed {seed}: {error}" for seed, error in failed.items()))


def _train_apart(job: str, seeds: list[int], flags: list[str]) -> dict[int, int]:
    """``marl-vlcm <job> seed=<s>`` for each seed, one process after another, each with this command's flags
    and overrides but its seed (a failed seed does not stop the others); returns the failed seeds' exit codes."""
    overrides = [o for o in _task_overrides() if not o.lstrip("+~").startswith(("seeds=", "seed="))]
    failed = {}
    for seed in seeds:
        command = [sys.executable, "-m", "marl_vlcm.cli", job, *flags, *overrides, f"seed={seed}"]
        if code := subprocess.run(command).returncode:
            failed[seed] = code
    return failed


def _record_code(runs: list) -> None:
    """Each finished run's ``code.json`` (``runs``: its config node and config file name), the modules this
    process imported (:mod:`marl_vlcm.provenance`)."""
    from marl_vlcm.io import atomic_path
    from marl_vlcm.provenance import code_record

    record = json.dumps(code_record(), indent=1)
    for node, name in runs:
        with atomic_path(Path(node.run_dir) / name.replace("config.yaml", "code.json")) as tmp:
            tmp.write_text(record)


def main(argv: list[str] | None = None) -> None:
    """Dispatch to a job; unknown jobs exit with the list of valid ones."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    job, overrides = argv[0], argv[1:]
    if job not in JOBS:
        raise SystemExit(f"unknown job {job!r}; valid jobs: {', '.join(sorted(JOBS))}")
    if job in POSITIONAL and overrides and "=" not in overrides[0] and not overrides[0].startswith("-"):
        overrides = [f"{POSITIONAL[job]}={overrides[0]}", *overrides[1:]]
    import hydra
    from omegaconf import OmegaConf

    from marl_vlcm.plugins import load_plugins
    from marl_vlcm.run_dir import OWNING_JOBS, check_run_dir

    load_plugins()  # the user's own critics and worlds, before the job registers its config groups
    module = importlib.import_module(JOBS[job])
    _register(module)

    # The presets package is the primary config path: with none, Hydra would take this package's folder,
    # whose sub-packages (critics, envs, ...) would then pass for config groups and capture overrides
    # such as ``compare critics=[...]``.
    @hydra.main(version_base="1.3", config_path=PRESETS, config_name=job)
    def _entry(cfg) -> None:
        # the runs the command asks for: one, or (``train seeds=[...]``) one per seed, each in its own folder
        runs = module.expand(cfg) if hasattr(module, "expand") else [cfg]
        # validate before writing anything: a rejected command must not overwrite a run's config.yaml
        job_cfgs = [OmegaConf.to_object(node) for node in runs]
        for node, job_cfg in zip(runs, job_cfgs):
            if hasattr(module, "validate"):
                module.validate(job_cfg)
            if job in OWNING_JOBS:  # another job's outputs, or a run that neither resume nor overwrite asks for
                check_run_dir(job, node.run_dir, resume=bool(getattr(job_cfg, "resume", False)),
                              overwrite=bool(getattr(job_cfg, "overwrite", False)))
        apart = None  # why the seeds of ``train seeds=[...]`` are trained one process each, when they are
        if len(runs) > 1:
            apart = module.stacking_obstacle(job_cfgs)
            if apart is None:
                module.check_stacked(job_cfgs)
        # a job's hold on its folders (a second collect into one is refused), taken before anything is written
        with module.hold(job_cfgs[0]) if hasattr(module, "hold") else contextlib.nullcontext():
            if "run_dir" not in cfg:  # a research job of the wing: its results record its settings (see JOBS)
                module.run(job_cfgs[0])
                return
            if apart:
                seeds = [node.seed for node in runs]
                print(f"seeds={seeds}: {apart}; training one process per seed, one after another", flush=True)
                if failed := _train_apart(job, seeds, flags):
                    raise RuntimeError("; ".join(f"seed {seed} failed ({code})" for seed, code in failed.items()))
                return
            _run(module, job, runs, job_cfgs, started_from)

    flags, overrides = _split_flags(overrides)
    # a child started from its run's config file (``-cd RUN_DIR -cn config``, :mod:`marl_vlcm.configs`) keeps it
    started_from = _config_file(flags)
    # Hydra's run dir is the working directory (which Hydra creates nothing in): the job's run_dir is made
    # by _entry once the job's checks pass, so a rejected command leaves no folder behind
    sys.argv = [f"marl-vlcm {job}", *flags, "hydra.run.dir=.",
                "hydra.sweep.dir=runs/sweeps/${now:%Y%m%d-%H%M%S}",
                "hydra.output_subdir=null", "hydra/job_logging=none", "hydra/hydra_logging=none",
                *overrides]
    _entry()


if __name__ == "__main__":
    main()
