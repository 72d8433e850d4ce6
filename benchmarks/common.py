"""Shared helpers of the benchmark scripts: timing, machine facts and atomic JSON results."""

from __future__ import annotations

import json
import os
import platform
import time
from collections.abc import Callable
from pathlib import Path

RESULTS = Path(__file__).resolve().parent / "results"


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


def best_rate(fn: Callable[[], int], repeats: int = 3) -> float:
    """Best of ``repeats`` runs of ``fn`` (which returns how many units it did), in units per second."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        units = fn()
        rates.append(units / (time.perf_counter() - start))
    return max(rates)


def write_results(name: str, results: dict) -> Path:
    """Write ``benchmarks/results/<name>.json`` atomically and return its path."""
    RESULTS.mkdir(parents=True, exist_ok=True)
    path = RESULTS / f"{name}.json"
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps({"machine": machine(), **results}, indent=2) + "\n")
    os.replace(tmp, path)
    return path
