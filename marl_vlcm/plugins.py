"""Your own critics and worlds on the command line: the modules that register them, imported before a job
composes its config (every job: ``train critic=<yours>``, ``pretrain critic=<yours>``, and ``evaluate-critic
checkpoint=<dir>``, which finds the critic its checkpoint names in the registry).

A module is named either in the ``MARL_VLCM_PLUGINS`` environment variable (comma-separated module names,
e.g. ``MARL_VLCM_PLUGINS=my_project.critics marl-vlcm train critic=linear``) or as an entry point of the
``marl_vlcm.plugins`` group in your package's ``pyproject.toml``::

    [project.entry-points."marl_vlcm.plugins"]
    my_critics = "my_project.critics"
"""

from __future__ import annotations

import importlib
import os
from importlib.metadata import entry_points

ENV_VAR = "MARL_VLCM_PLUGINS"
ENTRY_POINT_GROUP = "marl_vlcm.plugins"


def plugin_modules() -> list[str]:
    """The module names to import: the environment variable's, then the installed entry points'."""
    named = [name.strip() for name in os.environ.get(ENV_VAR, "").split(",") if name.strip()]
    return named + [ep.value.split(":")[0] for ep in entry_points(group=ENTRY_POINT_GROUP)]


def load_plugins() -> list[str]:
    """Import every plugin module once (a module that fails to import is an error naming it)."""
    modules = plugin_modules()
    for name in modules:
        try:
            importlib.import_module(name)
        except ImportError as error:
            raise ImportError(f"plugin module {name!r} (from {ENV_VAR} or the {ENTRY_POINT_GROUP!r} entry points) "
                              f"failed to import: {error}") from error
    return modules
