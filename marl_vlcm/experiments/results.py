"""What the research jobs of the wing write beside their figures: the machine they ran on, the command that
made them, and their result files, written atomically in the checkout's ``benchmarks/results/`` (or under a
prefix of the caller's). ``benchmarks/common.py`` re-exports :func:`machine` and :func:`write_results` for the
benchmarks."""

from __future__ import annotations

import dataclasses
import json
import os
import platform
import shlex
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from marl_vlcm.experiments.grid import CHECKOUT, hydra_value
from marl_vlcm.io import atomic_path

# the checkout's results folder (tracked by git): every research job's default outputs go here
RESULTS = CHECKOUT / "benchmarks" / "results"
# config fields that are the CLI's, not a setting of the job's figures
NOT_SETTINGS = ("defaults", "run_dir")


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo``), or the architecture where that is not readable."""
    cpuinfo = Path("/proc/cpuinfo")
    lines = cpuinfo.read_text().splitlines() if cpuinfo.is_file() else []
    names = [line.split(":", 1)[1].strip() for line in lines if line.startswith("model name")]
    return names[0] if names else platform.processor() or platform.machine()


def machine() -> dict:
    """What the figures were measured on: CPU model, torch's CPU kernels and whether bf16 is native there
    (bf16 figures depend on it), cores, load average."""
    import torch

    from marl_vlcm.precision import cpu_bf16_support

    support = cpu_bf16_support()
    return {"cpu": cpu_model(), "arch": platform.machine(), "cores": os.cpu_count(),
            "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(), "native_bf16": support.native,
            "bf16_support": support.reason, "load_average_1_5_15": list(os.getloadavg()),
            "python": platform.python_version(), "date": time.strftime("%Y-%m-%d")}


def write_results(name: str, results: dict) -> Path:
    """Write ``benchmarks/results/<name>.json`` (with :func:`machine`) atomically and return its path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"machine": machine(), **results}, indent=2) + "\n")
    os.replace(tmp, path)
    return path


def write_texts(prefix: str | os.PathLike, texts: Iterable[tuple[str, str]]) -> None:
    """Write each ``(suffix, text)`` to ``<prefix><suffix>`` (``.json``, ``.md``) atomically."""
    prefix = Path(prefix)
    prefix.parent.mkdir(parents=True, exist_ok=True)
    for suffix, text in texts:
        with atomic_path(prefix.with_suffix(suffix)) as tmp:
            tmp.write_text(text)


def settings(cfg: Any) -> dict[str, Any]:
    """A job config's settings as a dict (the CLI's fields left out)."""
    return {k: v for k, v in dataclasses.asdict(cfg).items() if k not in NOT_SETTINGS}


def shell_override(key: str, value: Any) -> str:
    """``key=value`` as a shell word: Hydra's syntax (:func:`~marl_vlcm.experiments.grid.hydra_value`), lists
    and dicts without spaces, quoted where the shell needs it."""
    if isinstance(value, (list, tuple, dict)):
        text = json.dumps(value, separators=(",", ":")).replace('"', "")
    else:
        text = hydra_value(value)
    return shlex.quote(f"{key}={text}")


def command_line(job: str, cfg: Any) -> str:
    """``marl-vlcm <job> key=value ...``: the command that makes ``cfg``, naming the settings that differ from
    the config's defaults (required ones always)."""
    defaults = {f.name: (f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default)
                for f in dataclasses.fields(cfg)}
    given = [shell_override(key, value) for key, value in settings(cfg).items()
             if key not in defaults or value != defaults[key]]
    return " ".join(["marl-vlcm", job, *given])


def check_choice(key: str, value: Any, choices: Sequence[Any]) -> None:
    """``value`` one of ``choices``; the error names the key, the value and the valid ones."""
    if value not in choices:
        raise ValueError(f"{key}={value!r} is invalid; valid: {', '.join(map(str, choices))}")


def check_choices(key: str, values: Sequence[Any], choices: Sequence[Any], *, empty: bool = False) -> None:
    """Every value of the list ``values`` one of ``choices`` (and the list not empty, unless ``empty``)."""
    if (not values and not empty) or any(v not in choices for v in values):
        raise ValueError(f"{key}={list(values)!r} is invalid; valid: a list of {', '.join(map(str, choices))}"
                         + ("" if empty else " (at least one)"))
