"""``marl-vlcm <job> [key=value ...]``: each job is a typed config dataclass composed by Hydra.

Overrides use Hydra syntax (``seed=1``, ``worlds=[offroad-3ag]``, ``-m`` for sweeps); the resolved
config is saved beside every run under ``<out_dir>/.hydra``.
"""

from __future__ import annotations

import importlib
import sys

# job name -> (module, config class); modules import only when their job runs.
JOBS: dict[str, tuple[str, str]] = {
    "demo": ("marl_vlcm.jobs.demo", "DemoConfig"),
}


def _usage() -> str:
    return "usage: marl-vlcm <job> [key=value ...]\njobs: " + ", ".join(sorted(JOBS))


def main(argv: list[str] | None = None) -> None:
    """Dispatch to a job; unknown jobs exit with the list of valid ones."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return
    job, overrides = argv[0], argv[1:]
    if job not in JOBS:
        raise SystemExit(f"unknown job {job!r}; valid jobs: {', '.join(sorted(JOBS))}")
    import hydra
    from hydra.core.config_store import ConfigStore
    from omegaconf import OmegaConf

    module_name, config_name = JOBS[job]
    module = importlib.import_module(module_name)
    config_cls = getattr(module, config_name)
    ConfigStore.instance().store(name=job, node=config_cls)

    @hydra.main(version_base="1.3", config_path=None, config_name=job)
    def _entry(cfg) -> None:
        module.run(OmegaConf.to_object(cfg))

    sys.argv = [f"marl-vlcm {job}", "hydra.run.dir=${out_dir}", "hydra.sweep.dir=${out_dir}/sweep",
                "hydra/job_logging=none", "hydra/hydra_logging=none", *overrides]
    _entry()


if __name__ == "__main__":
    main()
