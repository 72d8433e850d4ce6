"""``marl-vlcm <job> [key=value ...]``: each job is a typed config dataclass composed by Hydra.

Overrides use Hydra syntax (``seed=1``, ``env=vmas/balance``, ``-m seed=0,1,2`` for sweeps). Presets
and splits are yaml files shipped in the package (``marl_vlcm/conf/{preset,split}``, Hydra search path
``pkg://marl_vlcm.conf``); ``hydra.searchpath=[file://DIR]`` adds a folder of your own. Every run writes
its resolved config to ``<run_dir>/config.yaml`` and its command-line overrides to ``<run_dir>/overrides.yaml``
(``<job>.config.yaml`` / ``<job>.overrides.yaml`` in a folder holding another job's outputs, see
:mod:`marl_vlcm.run_dir`), after the job's checks: a rejected command writes nothing.
"""

from __future__ import annotations

import contextlib
import importlib
import sys
from pathlib import Path

# job name -> module with ``register_configs()`` (stores a config named after the job), ``run(cfg)`` and
# optionally ``validate(cfg)`` (called before the resolved config is written) and ``hold(cfg)`` (a context
# manager held from before the resolved config is written until ``run`` returns: ``collect``'s lock on its folder).
JOBS: dict[str, str] = {
    "demo": "marl_vlcm.jobs.demo",
    "train": "marl_vlcm.jobs.train",
    "evaluate-policy": "marl_vlcm.jobs.evaluate_policy",
    "plot-sweep": "marl_vlcm.jobs.plot_sweep",
    "collect": "marl_vlcm.jobs.collect",
    "check-data": "marl_vlcm.jobs.check_data",
    "pretrain": "marl_vlcm.jobs.pretrain",
    "pretrain-mlp": "marl_vlcm.jobs.pretrain_mlp",
    "evaluate-critic": "marl_vlcm.jobs.evaluate_critic",
    "compare": "marl_vlcm.jobs.compare",
    "critic-grid": "marl_vlcm.jobs.critic_grid",
    "pipeline": "marl_vlcm.jobs.pipeline",
}
# jobs whose first bare argument (no ``=``) sets a config key: ``marl-vlcm check-data DIR``.
POSITIONAL: dict[str, str] = {"check-data": "dir"}
PRESETS = "pkg://marl_vlcm.conf"


def _usage() -> str:
    return "usage: marl-vlcm <job> [key=value ...]\njobs: " + ", ".join(sorted(JOBS))


_REGISTERED: set[str] = set()  # top-level ConfigStore entries the last job registered


def _register(module) -> None:
    """Register a job's configs after forgetting those of a job run earlier in this process, so that
    one job's groups (``train``'s ``env``) do not capture another job's plain keys (``collect env=...``)."""
    from hydra.core.config_store import ConfigStore

    repo = ConfigStore.instance().repo
    for key in _REGISTERED:
        repo.pop(key, None)
    before = set(repo)
    module.register_configs()
    _REGISTERED.clear()
    _REGISTERED.update(set(repo) - before)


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
    from hydra.core.hydra_config import HydraConfig
    from omegaconf import OmegaConf

    from marl_vlcm.io import atomic_path
    from marl_vlcm.plugins import load_plugins
    from marl_vlcm.run_dir import OWNING_JOBS, check_run_dir, config_name

    load_plugins()  # the user's own critics and worlds, before the job registers its config groups
    module = importlib.import_module(JOBS[job])
    _register(module)

    # The presets package is the primary config path: with none, Hydra would take this package's folder,
    # whose sub-packages (critics, envs, ...) would then pass for config groups and capture overrides
    # such as ``compare critics=[...]``.
    @hydra.main(version_base="1.3", config_path=PRESETS, config_name=job)
    def _entry(cfg) -> None:
        # validate before writing anything: a rejected command must not overwrite a run's config.yaml
        job_cfg = OmegaConf.to_object(cfg)
        if hasattr(module, "validate"):
            module.validate(job_cfg)
        if job in OWNING_JOBS:  # another job's outputs, or a run that neither resume nor overwrite asks for
            check_run_dir(job, cfg.run_dir, resume=bool(getattr(job_cfg, "resume", False)),
                          overwrite=bool(getattr(job_cfg, "overwrite", False)))
        # a job's hold on its folders (a second collect into one is refused), taken before anything is written
        with module.hold(job_cfg) if hasattr(module, "hold") else contextlib.nullcontext():
            name = config_name(job, cfg.run_dir)  # another job's config.yaml stays as it is
            Path(cfg.run_dir).mkdir(parents=True, exist_ok=True)
            with atomic_path(Path(cfg.run_dir) / name) as tmp:
                tmp.write_text(OmegaConf.to_yaml(cfg, resolve=True))
            overrides_name = name.replace("config.yaml", "overrides.yaml")
            with atomic_path(Path(cfg.run_dir) / overrides_name) as tmp:  # Hydra's own, as on the command line
                tmp.write_text(OmegaConf.to_yaml(list(HydraConfig.get().overrides.task)))
            module.run(job_cfg)

    flags, overrides = _split_flags(overrides)
    # Hydra's run dir is the working directory (which Hydra creates nothing in): the job's run_dir is made
    # by _entry once the job's checks pass, so a rejected command leaves no folder behind
    sys.argv = [f"marl-vlcm {job}", *flags, "hydra.run.dir=.",
                "hydra.sweep.dir=runs/sweeps/${now:%Y%m%d-%H%M%S}",
                "hydra.output_subdir=null", "hydra/job_logging=none", "hydra/hydra_logging=none",
                *overrides]
    _entry()


if __name__ == "__main__":
    main()
