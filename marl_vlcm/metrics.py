"""Agreement between predicted values and returns: explained variance and Spearman rank correlation, in
numpy, shared by MAPPO's on-policy value quality and the critics' pretraining fit."""

from __future__ import annotations

import numpy as np


def explained_variance(pred: np.ndarray, target: np.ndarray) -> float:
    """``1 - Var(target - pred) / Var(target)`` (NaN when the target is constant or empty)."""
    pred, target = np.asarray(pred, np.float64), np.asarray(target, np.float64)
    if target.size < 2 or np.var(target) == 0:
        return float("nan")
    return float(1.0 - np.var(target - pred) / np.var(target))


def average_ranks(x: np.ndarray) -> np.ndarray:
    """1-based ranks, ties given their average rank (as ``scipy.stats.rankdata``, without importing scipy,
    whose import would land in the first iteration's timings)."""
    _, inverse, counts = np.unique(x, return_inverse=True, return_counts=True)
    ends = np.cumsum(counts)
    return ((ends - counts + 1 + ends) / 2.0)[inverse.reshape(-1)]


def spearman(pred: np.ndarray, target: np.ndarray) -> float:
    """Spearman rank correlation (ties averaged; NaN when either side is constant or empty)."""
    pred, target = np.asarray(pred, np.float64).ravel(), np.asarray(target, np.float64).ravel()
    if target.size < 2 or np.ptp(target) == 0 or np.ptp(pred) == 0:
        return float("nan")
    return float(np.corrcoef(average_ranks(pred), average_ranks(target))[0, 1])
