"""A job's resolved config as a file that starts the job again: ``marl-vlcm <job> -cd DIR -cn config``.

Every run's ``config.yaml`` is such a file: Hydra's defaults list (the job's schema, then the group choices the
run made, e.g. ``env`` and ``critic`` of ``train``) above every resolved value, so Hydra reads it back as the
same typed config (``resume=true`` and other overrides still apply on top). A job that starts others (a grid,
the pipeline) builds each child's config as a dataclass (:func:`compose` once, then ``dataclasses.replace``),
writes it once (:func:`write`) and starts the child from it (:func:`start_flags`): settings travel as typed
fields, never as edited argument strings.
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

# group choices a config file leaves out (besides Hydra's own): presets of values, already resolved into it
RESOLVED_GROUPS = ("preset", "split")
CONFIG_NAME = "config"  # the file a run writes and a child starts from: ``<run_dir>/config.yaml``

# job name -> module with ``register_configs()`` (stores a config named after the job), ``run(cfg)`` and
# optionally ``validate(cfg)`` (called before the resolved config is written) and ``hold(cfg)`` (a context
# manager held from before the resolved config is written until ``run`` returns: ``collect``'s lock on its folder).
# The jobs of the experiments wing (``marl_vlcm.experiments``) are reached through these names alone: no core
# module imports the wing. A job whose config has no ``run_dir`` (the wing's research jobs, whose results
# record their settings and command) gets no ``config.yaml`` written.
JOBS: dict[str, str] = {
    "demo": "marl_vlcm.jobs.demo",
    "train": "marl_vlcm.jobs.train",
    "evaluate-policy": "marl_vlcm.jobs.evaluate_policy",
    "plot-sweep": "marl_vlcm.experiments.plot_sweep",
    "collect": "marl_vlcm.jobs.collect",
    "check-data": "marl_vlcm.jobs.check_data",
    "pretrain": "marl_vlcm.jobs.pretrain",
    "pretrain-mlp": "marl_vlcm.jobs.pretrain_mlp",
    "evaluate-critic": "marl_vlcm.jobs.evaluate_critic",
    "compare": "marl_vlcm.experiments.compare",
    "critic-grid": "marl_vlcm.experiments.critic_grid",
    "pipeline": "marl_vlcm.experiments.pipeline",
    # the research jobs of the wing: the long benchmarks' grids and the reports read from their run folders
    "critic-protocol": "marl_vlcm.experiments.critic_protocol",
    "pretrain-budget": "marl_vlcm.experiments.pretrain_budget",
    "protocol-variants": "marl_vlcm.experiments.protocol_variants",
    "rware-curves": "marl_vlcm.experiments.rware_curves",
    "language-ablations": "marl_vlcm.experiments.language_ablations",
    "language-report": "marl_vlcm.experiments.language_report",
    "compare-tables": "marl_vlcm.experiments.compare_tables",
    "contrast-level": "marl_vlcm.experiments.contrast_level",
    "keep-runs": "marl_vlcm.experiments.keep_runs",
}
PRESETS = "pkg://marl_vlcm.conf"


_REGISTERED: set[str] = set()  # top-level ConfigStore entries the last job registered


def register_job(module: Any) -> None:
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


def chosen_groups(choices: Mapping[str, Any]) -> dict[str, str]:
    """The job's own group choices among Hydra's ``runtime.choices`` (``hydra/*``, presets and unset groups
    out)."""
    return {group: str(option) for group, option in choices.items()
            if option is not None and not group.startswith("hydra") and group not in RESOLVED_GROUPS}


def document(job: str, cfg: Any, choices: Mapping[str, Any]) -> str:
    """The yaml of ``cfg`` (a job's config: a dataclass or an OmegaConf node) that starts ``job`` again: its
    defaults list (the job, then an ``override`` per group choice) above every value, resolved."""
    from omegaconf import DictConfig, OmegaConf

    node = cfg if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    values = OmegaConf.to_container(node, resolve=True)
    values.pop("defaults", None)
    defaults: list[Any] = [job, *({f"override {g}": o} for g, o in chosen_groups(choices).items()), "_self_"]
    return OmegaConf.to_yaml(OmegaConf.create({"defaults": defaults, **values}))


def write(path: str | Path, job: str, cfg: Any, choices: Mapping[str, Any]) -> Path:
    """Write :func:`document` to ``path`` atomically (nothing when it already holds that text); the path."""
    from marl_vlcm.io import atomic_path

    path, text = Path(path), document(job, cfg, choices)
    if not (path.is_file() and path.read_text() == text):
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_path(path) as tmp:
            tmp.write_text(text)
    return path


def start_flags(path: str | Path) -> list[str]:
    """The ``marl-vlcm <job>`` flags that start the job from the config file ``path``."""
    path = Path(path).resolve()
    return ["--config-dir", str(path.parent), "--config-name", path.stem]


_COMPOSED: dict[tuple[str, tuple[str, ...]], tuple[Any, dict[str, str]]] = {}


def compose(job: str, overrides: Sequence[str] = ()) -> tuple[Any, dict[str, str]]:
    """``marl-vlcm <job> <overrides>`` composed by Hydra in this process, as the CLI would (plugins loaded, the
    job's configs registered): its config as an OmegaConf node typed by the job's schema, and its group choices.
    Interpolations (``run_dir``'s ``${seed}``, a clip stream's seed) stay unresolved until :func:`merged` turns
    the node into the dataclass, so they follow the settings merged in. Cached by arguments; each call returns
    a copy."""
    import copy

    key = (job, tuple(overrides))
    if key not in _COMPOSED:
        import contextlib

        from hydra import compose as hydra_compose
        from hydra import initialize_config_module
        from hydra.core.global_hydra import GlobalHydra
        from omegaconf import open_dict

        from marl_vlcm.plugins import load_plugins

        load_plugins()
        register_job(importlib.import_module(JOBS[job]))
        context = contextlib.nullcontext() if GlobalHydra.instance().is_initialized() else \
            initialize_config_module(config_module=PRESETS.removeprefix("pkg://"), version_base="1.3")
        with context:
            node = hydra_compose(job, overrides=list(overrides), return_hydra_config=True)
        choices = chosen_groups(node.hydra.runtime.choices)
        with open_dict(node):
            del node["hydra"]
        _COMPOSED[key] = (node, choices)
    node, choices = _COMPOSED[key]
    return copy.deepcopy(node), dict(choices)


def merged(cfg: Any, settings: Mapping[str, Any]) -> Any:
    """``cfg`` (a dataclass, or a node of :func:`compose`) with ``settings`` (``{dotted key: value}``) merged in
    by OmegaConf against its schema, as the dataclass (interpolations resolved after the merge): a key it lacks
    or a value of the wrong type raises, naming the key."""
    import contextlib

    from omegaconf import DictConfig, OmegaConf, open_dict

    node = cfg.copy() if isinstance(cfg, DictConfig) else OmegaConf.structured(cfg)
    for key, value in settings.items():
        parent = OmegaConf.select(node, key.rpartition(".")[0]) if "." in key else node
        # a free-form dict field (a world's ``env.overrides``) takes new keys; a dataclass node refuses them
        free = isinstance(parent, DictConfig) and OmegaConf.get_type(parent) is dict
        with open_dict(parent) if free else contextlib.nullcontext():
            OmegaConf.update(node, key, value, merge=True)
    return OmegaConf.to_object(node)


def dotlist(overrides: Sequence[str], setting: str) -> dict[str, Any]:
    """``key=value`` strings (yaml values; a leading ``+`` is allowed, as for Hydra) as ``{key: value}``; a
    ``ValueError`` names ``setting`` and an entry that is not one (a ``~`` deletion, a bare word)."""
    import yaml

    out: dict[str, Any] = {}
    for entry in overrides:
        key, sep, value = entry.partition("=")
        key = key.lstrip("+")
        if not sep or not key or key.startswith("~"):
            raise ValueError(f"{setting}: {entry!r} is invalid; valid: key=value settings (e.g. algorithm.epochs=2)")
        out[key] = yaml.safe_load(value) if value else None
    return out


# settings of a run's config that do not change its results (a grid may continue with others)
NOT_RESULTS = ("run_dir", "threads", "resume", "defaults")


def resolved(cfg: Any, skip: Sequence[str] = NOT_RESULTS) -> dict[str, Any]:
    """A resolved config (a dataclass) as JSON values, without the top-level settings ``skip``: what a grid's
    run record holds of it."""
    import json

    values = json.loads(json.dumps(dataclasses.asdict(cfg), default=str))
    return {k: v for k, v in values.items() if k not in skip}

