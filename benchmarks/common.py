"""Shared helpers of the benchmark scripts: timing, and (from the experiments wing's
:mod:`marl_vlcm.experiments.results`, which its research jobs write with) machine facts and atomic JSON results."""

from __future__ import annotations

import time
from collections.abc import Callable

from marl_vlcm.experiments.results import RESULTS, cpu_model, machine, write_results

__all__ = ["RESULTS", "best_rate", "cpu_model", "machine", "write_results"]


def best_rate(fn: Callable[[], int], repeats: int = 3) -> float:
    """Best of ``repeats`` runs of ``fn`` (which returns how many units it did), in units per second."""
    rates = []
    for _ in range(repeats):
        start = time.perf_counter()
        units = fn()
        rates.append(units / (time.perf_counter() - start))
    return max(rates)

