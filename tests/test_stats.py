"""Statistics of the critic comparison on synthetic scores: who won (winner / tie / nobody learned),
bootstrap CIs, curve summaries and the rliable aggregates."""

from __future__ import annotations

import numpy as np
import pytest

from marl_vlcm import stats


def test_verdict_names_a_winner_only_when_the_ci_excludes_a_tie() -> None:
    clear = stats.verdict({"mlp": [1.0, 1.1, 0.9, 1.0, 1.05], "vlcm-frozen": [3.0, 3.1, 2.9, 3.05, 2.95]}, chance=0.0,
                          margin=0.1)
    assert clear.kind == "winner" and clear.winner == "vlcm-frozen" and "excludes a tie" in clear.text
    noisy = stats.verdict({"mlp": [1.0, 3.0, 2.0, 0.5, 2.5], "vlcm-frozen": [1.5, 2.8, 2.2, 1.0, 2.6]}, chance=0.0)
    assert noisy.kind == "tie" and noisy.winner is None and "includes 0" in noisy.text


def test_verdict_says_nobody_learned_when_every_critic_is_within_noise_of_random() -> None:
    # RWARE at a tiny budget: both critics score ~0, the random policy's return
    scores = {"mlp": [0.0, 0.0, 0.0], "vlcm-frozen": [0.0, 0.05, 0.0]}
    result = stats.verdict(scores, chance=0.0, margin=0.1)
    assert result.kind == "nobody" and result.winner is None and "no critic learned" in result.text
    assert stats.verdict(scores).kind == "nobody"  # no random-policy return known: zero is the bar
    assert stats.verdict({"mlp": [5.0], "vlcm-frozen": [1.0]}).kind == "seeds"  # one seed: no CI, no winner
    two = stats.verdict({"mlp": [5.0, 5.1, 4.9], "vlcm-frozen": [1.0, 1.1]})
    assert two.kind == "seeds" and "vlcm-frozen 2" in two.text  # 2 seeds: too few for a bootstrap CI


def test_bootstrap_ci_covers_the_mean_and_shrinks_with_seeds() -> None:
    rng = np.random.default_rng(0)
    few, many = rng.normal(size=5), rng.normal(size=500)
    a, b = stats.bootstrap_mean(few), stats.bootstrap_mean(many)
    assert a.low <= a.value <= a.high and b.low <= b.value <= b.high
    assert b.high - b.low < a.high - a.low
    curve = stats.bootstrap_mean(rng.normal(size=(6, 4)))  # a band: one interval per curve point
    assert np.shape(curve.low) == (4,)


def test_curve_summaries() -> None:
    frames = np.array([0.0, 10.0, 20.0])
    values = np.array([[0.0, 1.0, 2.0], [1.0, 1.0, 1.0]])
    assert stats.area_under_curve(frames, values) == pytest.approx([1.0, 1.0])
    assert stats.frames_to(frames, values, 1.5) == [20.0, None]
    assert stats.normalise(np.array([0.0, 5.0, 10.0]), 0.0, 10.0) == pytest.approx([0.0, 0.5, 1.0])
    assert np.isnan(stats.normalise(np.array([1.0]), 2.0, 2.0)).all()  # expert no better than random
    curves = [[{"frames": 1, "r": 1.0}, {"frames": 2, "r": 2.0}], [{"frames": 1, "r": 3.0}]]
    f, v = stats.curve_matrix(curves, "r")
    assert f.tolist() == [1.0] and v.tolist() == [[1.0], [3.0]]  # the points every run has


def test_rliable_aggregates(tmp_path) -> None:
    rng = np.random.default_rng(0)
    scores = {"mlp": rng.normal(0.5, 0.05, (5, 3)), "vlcm-frozen": rng.normal(0.9, 0.05, (5, 3))}
    iqm = stats.aggregate_iqm(scores, reps=200)
    assert iqm["vlcm-frozen"].low > iqm["mlp"].high  # well separated
    assert iqm["mlp"].low <= iqm["mlp"].value <= iqm["mlp"].high
    improvement = stats.probability_of_improvement(scores, "mlp", reps=200)
    assert set(improvement) == {"vlcm-frozen"} and improvement["vlcm-frozen"].value == pytest.approx(1.0)
    assert (stats.aggregate_iqm(scores, reps=200, seed=3)["mlp"].low
            == stats.aggregate_iqm(scores, reps=200, seed=3)["mlp"].low)
    path = stats.plot_performance_profiles(scores, tmp_path / "profiles.png", reps=50)
    assert path.stat().st_size > 1000
