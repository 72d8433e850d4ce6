"""Agreement between predicted values and returns: explained variance and Spearman rank correlation, in
numpy, shared by MAPPO's on-policy value quality and the critics' pretraining fit; and the cluster (episode)
bootstrap of such figures with their ``value [lo, hi]`` text, shared by ``evaluate-critic`` and the
experiments' statistics (:mod:`marl_vlcm.experiments.stats` re-exports them).

Figures computed on clips that come in correlated groups (the clips of one episode share its policy level,
start and terrain) get a cluster bootstrap: :func:`cluster_bootstrap` resamples whole clusters with
replacement and recomputes every statistic on the rows of the drawn clusters; the interval is the percentile
interval of those replicates (``scipy.stats.bootstrap`` resamples rows only, hence this helper)."""

from __future__ import annotations

from collections.abc import Callable, Sequence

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


# -- intervals resampled by cluster (episode) ----------------------------------------------------------

def cluster_indices(clusters: Sequence) -> list[np.ndarray]:
    """Row indices of each distinct cluster label, in order of first appearance."""
    labels = np.asarray(clusters)
    if labels.ndim != 1:
        raise ValueError(f"clusters must be one label per row, got shape {labels.shape}")
    _, first, inverse = np.unique(labels, return_index=True, return_inverse=True)
    order = np.argsort(first)  # cluster ids by first appearance
    return [np.flatnonzero(inverse == c) for c in order]


def cluster_resamples(clusters: Sequence, resamples: int, seed: int) -> list[np.ndarray]:
    """Row indices of ``resamples`` bootstrap samples: each draws as many clusters as there are, with
    replacement, and takes all rows of every drawn cluster."""
    groups = cluster_indices(clusters)
    if not groups:
        raise ValueError("cluster_resamples needs at least one row")
    rng = np.random.default_rng(seed)
    draws = rng.integers(0, len(groups), size=(resamples, len(groups)))
    return [np.concatenate([groups[c] for c in row]) for row in draws]


def cluster_bootstrap(statistic: Callable[[np.ndarray], dict[str, float]], clusters: Sequence, *,
                      resamples: int = 2000, confidence: float = 0.95,
                      seed: int = 0) -> dict[str, tuple[float, float]]:
    """Percentile ``confidence`` interval of each figure ``statistic`` returns, resampling clusters.

    Args:
        statistic: maps row indices (into the arrays it closes over) to named figures.
        clusters: one label per row (e.g. the episode key of each clip).
        resamples: bootstrap replicates (seeded by ``seed``: the same call gives the same intervals).
        confidence: coverage of the interval, e.g. 0.95 for the 2.5 and 97.5 percentiles.

    Returns:
        ``{name: (lo, hi)}``; replicates where a figure is NaN (e.g. a Spearman rho on a resample whose
        truths are all equal) are left out of its interval, and a figure NaN on every replicate gets
        ``(nan, nan)``. With one cluster the interval is the point value (nothing to resample).
    """
    if resamples < 1:
        raise ValueError(f"resamples={resamples} is invalid: expected an int >= 1")
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence={confidence} is invalid: expected a float in (0, 1)")
    replicates = [statistic(rows) for rows in cluster_resamples(clusters, resamples, seed)]
    alpha = (1.0 - confidence) / 2.0
    out: dict[str, tuple[float, float]] = {}
    for name in replicates[0]:
        values = np.array([r[name] for r in replicates], dtype=float)
        values = values[np.isfinite(values)]
        out[name] = ((float(np.quantile(values, alpha)), float(np.quantile(values, 1.0 - alpha)))
                     if values.size else (float("nan"), float("nan")))
    return out


def format_with_ci(value: float, ci: Sequence[float] | None = None, spec: str = ".3f") -> str:
    """``value [lo, hi]`` (the value alone when there is no finite interval)."""
    text = f"{value:{spec}}"
    if ci is None or not all(np.isfinite(ci)):
        return text
    return f"{text} [{ci[0]:{spec}}, {ci[1]:{spec}}]"
