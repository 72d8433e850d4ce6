"""Episode-clustered bootstrap intervals and the adaptive (per-world) conformal recalibration."""

from __future__ import annotations

import numpy as np
import pytest

from marl_vlcm.experiments.stats import (
    cluster_bootstrap,
    cluster_indices,
    cluster_resamples,
    format_with_ci,
    intervals_separate,
)
from marl_vlcm.jobs.evaluate_critic import adaptive_coverage, clip_allocation, metrics_with_ci


def clustered_sample(clusters: int = 20, per_cluster: int = 10, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Rows sharing a strong per-cluster effect (as the clips of one episode share its level and start)."""
    rng = np.random.default_rng(seed)
    effect = rng.normal(0.0, 1.0, clusters)
    labels = np.repeat(np.arange(clusters), per_cluster)
    return effect[labels] + rng.normal(0.0, 0.1, labels.size), labels


def test_cluster_intervals_are_wider_than_iid_ones_on_correlated_rows() -> None:
    """With 10 near-copies per cluster there are ~20 independent draws, not 200: the clustered interval of
    the mean is about sqrt(10) times the row-resampled one, and it covers the mean of the cluster effects."""
    x, labels = clustered_sample()
    mean = lambda i: {"mean": float(np.mean(x[i]))}  # noqa: E731
    clustered = cluster_bootstrap(mean, labels, resamples=1000, seed=1)["mean"]
    naive = cluster_bootstrap(mean, np.arange(x.size), resamples=1000, seed=1)["mean"]
    ratio = (clustered[1] - clustered[0]) / (naive[1] - naive[0])
    assert 2.0 < ratio < 5.0, ratio
    assert clustered[0] < x.mean() < clustered[1]
    assert cluster_bootstrap(mean, labels, resamples=1000, seed=1)["mean"] == clustered  # seeded


def test_cluster_resamples_draw_whole_clusters() -> None:
    labels = np.array(["b", "a", "b", "c", "a", "b"])
    assert [g.tolist() for g in cluster_indices(labels)] == [[0, 2, 5], [1, 4], [3]]
    for rows in cluster_resamples(labels, resamples=50, seed=0):
        drawn = labels[rows]
        for name, size in (("a", 2), ("b", 3), ("c", 1)):
            assert (drawn == name).sum() % size == 0  # a cluster comes with all its rows or not at all
    one = cluster_bootstrap(lambda i: {"n": float(len(i))}, np.zeros(4), resamples=10)
    assert one["n"] == (4.0, 4.0)  # a single cluster: nothing to resample
    nan = cluster_bootstrap(lambda i: {"v": float("nan")}, labels, resamples=10)
    assert all(np.isnan(nan["v"]))
    with pytest.raises(ValueError, match="resamples=0 is invalid"):
        cluster_bootstrap(lambda i: {}, labels, resamples=0)


def test_intervals_separate_and_clip_allocation() -> None:
    assert intervals_separate((0.1, 0.2), (0.3, 0.4)) and intervals_separate((0.3, 0.4), (0.1, 0.2))
    assert not intervals_separate((0.1, 0.3), (0.2, 0.4)) and not intervals_separate((0.1, float("nan")), (0.3, 0.4))
    counts = clip_allocation(episodes=7, clips=20, seed=3)
    assert counts.sum() == 20 and set(counts.tolist()) == {2, 3}
    assert clip_allocation(episodes=100, clips=50, seed=0).max() == 1
    assert format_with_ci(0.12345, [0.1, 0.2]) == "0.123 [0.100, 0.200]" and format_with_ci(1.0, None) == "1.000"
    assert (format_with_ci(0.5, [float("nan"), 1.0]) == "0.500"
            and format_with_ci(-0.2, [-0.3, 0.1], "+.2f") == "-0.20 [-0.30, +0.10]")


def test_metrics_with_ci_cluster_by_episode() -> None:
    rng = np.random.default_rng(0)
    episodes = np.repeat(np.arange(30), 5)
    truth = rng.normal(0, 1, 30)[episodes] + rng.normal(0, 0.3, episodes.size)
    pred = truth + rng.normal(0.2, 0.5, 30)[episodes]  # an error shared by an episode's clips
    m = metrics_with_ci(pred, truth, pred - 1.0, pred + 1.0, episodes, resamples=500, confidence=0.95, seed=0)
    assert m["episodes"] == 30 and m["clips"] == 150
    for key in ("spearman", "mse", "mae", "bias", "mpiw", "picp"):
        lo, hi = m["ci"][key]
        assert lo <= m[key] <= hi, key
    assert m["ci"]["bias"][0] < 0.2 < m["ci"]["bias"][1] and m["ci"]["mpiw"] == [2.0, 2.0]


def shifted_world(shift: float, episodes: int = 40, test_clips: int = 4, adapt_clips: int = 16,
                  seed: int = 0) -> dict:
    """A world whose truths sit ``shift`` above the ID-calibrated intervals ``pred +- 1`` (which cover
    about 95% of ID truths, noise sd 0.5)."""
    rng = np.random.default_rng(seed)

    def clips(index: np.ndarray) -> dict[str, np.ndarray]:
        pred = rng.normal(0.0, 2.0, index.size)
        truth = pred + shift + rng.normal(0.0, 0.5, index.size)
        return {"pred": pred, "truth": truth, "lower": pred - 1.0, "upper": pred + 1.0, "episode": index}

    return {"test": clips(np.repeat(np.arange(episodes), test_clips)),
            "adapt": clips(np.repeat(np.arange(5), adapt_clips))}


def test_adaptive_conformal_moves_coverage_toward_the_target_on_a_shifted_world() -> None:
    target = 0.9
    rows = adaptive_coverage(shifted_world(shift=1.5), [0, 1, 2, 5], target, resamples=300, confidence=0.95, seed=0)
    by_k = {r["k"]: r for r in rows}
    assert [r["calibration_clips"] for r in rows] == [0, 16, 32, 80]
    assert {r["episodes"] for r in rows} == {35}  # all k on the same held-out episodes 5..39
    assert by_k[0]["picp"] < 0.4  # ID margins miss the shifted truths
    for k in (1, 2, 5):
        assert abs(by_k[k]["picp"] - target) < abs(by_k[0]["picp"] - target) - 0.3, k
        assert by_k[k]["margin_shift"] > 1.0 and by_k[k]["mpiw"] > by_k[0]["mpiw"]
    assert abs(by_k[5]["picp"] - target) < 0.08
    lo, hi = by_k[5]["ci"]["picp"]
    assert lo <= by_k[5]["picp"] <= hi and hi - lo > 0
    # an unshifted world needs (almost) no change: the recalibration does not blindly widen
    rows = adaptive_coverage(shifted_world(shift=0.0), [0, 5], target, resamples=50, confidence=0.95, seed=0)
    assert rows[1]["margin_shift"] < 0.0 and abs(rows[1]["picp"] - target) < 0.08
    with pytest.raises(ValueError, match="leaves no test episode"):
        adaptive_coverage(shifted_world(0.0, episodes=5), [0, 5], target, resamples=10, confidence=0.95, seed=0)
