"""Statistics of the critic comparison on synthetic scores: who won (winner / tie / nobody learned),
t-intervals and paired t-tests, curve summaries and the rliable aggregates."""

from __future__ import annotations

import numpy as np
import pytest

from marl_vlcm.experiments import stats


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
    assert two.kind == "seeds" and "vlcm-frozen 2" in two.text  # 2 seeds: too few for a CI


def test_t_interval_covers_the_mean_and_shrinks_with_seeds() -> None:
    from scipy.stats import t as student

    rng = np.random.default_rng(0)
    few, many = rng.normal(size=5), rng.normal(size=500)
    a, b = stats.t_interval(few), stats.t_interval(many)
    assert a.low <= a.value <= a.high and b.low <= b.value <= b.high
    assert b.high - b.low < a.high - a.low
    assert a.high - a.value == pytest.approx(student.ppf(0.975, 4) * few.std(ddof=1) / np.sqrt(5))
    curve = stats.t_interval(rng.normal(size=(6, 4)))  # a band: one interval per curve point
    assert np.shape(curve.low) == (4,)
    one = stats.t_interval(np.array([2.0]))
    assert (one.low, one.high) == (2.0, 2.0)  # one seed: the point
    gaps = stats.t_interval(np.array([[1.0, np.nan], [3.0, np.nan], [np.nan, 4.0]]))
    assert gaps.value.tolist() == [2.0, 4.0] and gaps.low[1] == 4.0  # NaNs left out per column


def test_t_interval_holds_its_level_where_the_percentile_bootstrap_does_not() -> None:
    """Over 3 and 5 seeds of normal scores the t-interval covers the mean 95% of the time; the percentile
    bootstrap (whose resamples never spread wider than the seeds) far less."""
    rng = np.random.default_rng(0)
    for n, bootstrap_most in ((3, 0.85), (5, 0.92)):
        samples = rng.normal(size=(400, n))
        t_cover = np.mean([(lambda i: i.low <= 0 <= i.high)(stats.t_interval(x)) for x in samples])
        boot_cover = np.mean([(lambda i: i.low <= 0 <= i.high)(stats.bootstrap_mean(x, 500, k))
                              for k, x in enumerate(samples[:200])])
        assert 0.92 <= t_cover <= 0.98 and boot_cover < bootstrap_most, (n, t_cover, boot_cover)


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


def test_paired_contrast_is_the_paired_t_test_and_pairs_the_seeds() -> None:
    """The interval and p-value are scipy's paired t-test on the differences; pairing removes a shared seed
    effect that an unpaired comparison cannot see through; degenerate inputs give the point."""
    from scipy.stats import ttest_rel

    rng = np.random.default_rng(1)
    seed_effect = rng.normal(0, 5, 8)  # seeds differ a lot, both critics alike
    a, b = seed_effect + 1.0 + rng.normal(0, 0.3, 8), seed_effect + rng.normal(0, 0.3, 8)
    contrast, reference = stats.paired_contrast(a, b), ttest_rel(a, b)
    interval = reference.confidence_interval(0.95)
    assert contrast.value == pytest.approx(float(np.mean(a - b)))
    assert (contrast.low, contrast.high) == pytest.approx((interval.low, interval.high))
    assert contrast.p_value == pytest.approx(reference.pvalue)
    assert contrast.low > 0 and contrast.p_value < 0.01 and contrast.seeds == 8
    assert stats.welch_difference(a, b).low < 0  # unpaired: the seed effect swamps the difference
    null = stats.paired_contrast(seed_effect + rng.normal(0, 1, 8), seed_effect + rng.normal(0, 1, 8))
    assert null.low < 0 < null.high and null.p_value > 0.05
    assert stats.paired_contrast([1.0, np.nan, 3.0], [0.0, 1.0, 2.0]).seeds == 2  # a NaN drops its pair
    same = stats.paired_contrast([2.0, 3.0, 4.0], [1.0, 2.0, 3.0])
    assert (same.low, same.high, same.p_value) == (1.0, 1.0, 0.0)
    with pytest.raises(ValueError, match="one length"):
        stats.paired_contrast([1.0, 2.0], [1.0])


@pytest.mark.parametrize("seeds", [3, 5])
def test_paired_contrast_holds_its_level_under_no_difference(seeds: int) -> None:
    """Differences with no effect (normal, and heavy-tailed: Laplace) give p < 0.05 about 5% of the time,
    and the CI excludes 0 exactly when they do. A bootstrap p-value of 3 or 5 differences fails this: it
    sits at its floor whenever they share a sign (1 in 4 at 3 seeds). (Strongly skewed differences push
    the t-test above its level: `marl-vlcm contrast-level` measures it.)"""
    rng = np.random.default_rng(seeds)
    for draw in (lambda size: rng.normal(size=size), lambda size: rng.laplace(size=size)):
        contrasts = [stats.paired_contrast(d, np.zeros(seeds)) for d in draw((400, seeds))]
        rejected = np.array([c.p_value < 0.05 for c in contrasts])
        assert rejected.mean() <= 0.09, (seeds, rejected.mean())
        assert (rejected == np.array([c.low > 0 or c.high < 0 for c in contrasts])).all()


def test_best_is_chosen_on_the_verdict_basis() -> None:
    """``best`` is the critic (other than the other side) with the highest mean on the task's basis: the
    final return, or the AUC where the from-scratch critic has not levelled off."""
    critics = {"mlp": {"seeds": [0, 1, 2], "final": [1.0, 1.0, 1.0], "auc": [0.0, 0.0, 0.0]},
               "fast": {"seeds": [0, 1, 2], "final": [2.0, 2.0, 2.1], "auc": [5.0, 5.0, 5.1]},
               "late": {"seeds": [0, 1, 2], "final": [3.0, 3.0, 3.1], "auc": [1.0, 1.0, 1.1]}}
    contrast = [("best against mlp", "best", "mlp")]
    for measure, best in (("final", "late"), ("auc", "fast")):
        rows = stats.task_contrasts({"critics": critics, "basis": {"measure": measure}}, contrast, 3)
        assert rows["best against mlp"]["a"] == best


def test_holm_adjusts_step_down() -> None:
    """Holm's adjusted p-values on a textbook family: sorted p (0.01, 0.04, 0.03, 0.20) -> 0.04, 0.09, 0.09, 0.20."""
    family = {name: stats.Contrast(0.0, 0.0, 0.0, p, 5) for name, p in
              (("a", 0.01), ("b", 0.04), ("c", 0.03), ("d", 0.20))}
    declared = stats.holm(family)
    assert {k: round(v.p_holm, 4) for k, v in family.items()} == {"a": 0.04, "b": 0.09, "c": 0.09, "d": 0.2}
    assert declared == {"a": True, "b": False, "c": False, "d": False}
    assert "Holm p 0.040" in family["a"].text()


def test_correct_contrasts_adds_holm_and_the_family_wise_interval() -> None:
    """Over a family of m figures the family-wise interval is the t-interval at level 1 - 0.05 / m, and it
    excludes 0 exactly when m x p < 0.05 (Bonferroni), which Holm then declares too."""
    from scipy.stats import t as student

    rng = np.random.default_rng(3)
    rows = {f"c{k}": {"waiting": False, "final": stats.paired_contrast(rng.normal(shift, 1, 5), np.zeros(5)),
                      "auc": stats.paired_contrast(rng.normal(0, 1, 5), np.zeros(5))}
            for k, shift in enumerate((0.0, 1.0, 6.0))}
    rows["later"] = {"waiting": True}
    tasks = {"task": rows}
    assert stats.correct_contrasts(tasks) == 6
    for name in ("c0", "c1", "c2"):
        for measure in ("final", "auc"):
            c = tasks["task"][name][measure]
            half = student.ppf(1 - 0.05 / 12, 4) * c["se"]
            assert (c["family_low"], c["family_high"]) == pytest.approx((c["value"] - half, c["value"] + half))
            assert c["family_low"] <= c["low"] and c["high"] <= c["family_high"]
            excludes = c["family_low"] > 0 or c["family_high"] < 0
            assert excludes == (6 * c["p_value"] < 0.05)
            assert c["declared"] or not excludes
    assert tasks["task"]["c2"]["final"]["declared"] and not tasks["task"]["c0"]["final"]["declared"]


def test_censored_frames_to_keeps_the_seeds_that_never_reach() -> None:
    """One seed of five reaching it has no median (it lies past the budget), not that seed's frames."""
    budget = 614_400
    survivor = stats.censored_frames_to([614_400, None, None, None, None], budget)
    assert survivor["median"] is None and survivor["fraction"] == 0.2
    assert survivor["median_text"] == "> 614,400 (1/5 reach it)"
    three = stats.censored_frames_to([100.0, None, 300.0, 200.0, None], budget)
    assert three["median"] == 300.0 and three["reached"] == 3  # the 3rd of 5 seeds, the others after it
    assert stats.censored_frames_to([100.0, 200.0, None, None], budget)["median"] == 200.0  # half by 200
    assert stats.censored_frames_to([], budget)["median"] is None


def test_a_task_that_has_just_begun_waits_outside_the_aggregates(tmp_path) -> None:
    """On a partial grid the aggregates cover the tasks where every critic has its runs, not the critics that
    have runs on every task: one task with a single critic under way must not push the others out."""
    rng = np.random.default_rng(0)
    refs = {"random": 0.0, "expert": 1.0}

    def critic(n: int) -> dict[str, list[float]]:
        return {"final": rng.normal(0.5, 0.1, n).tolist(), "auc": rng.normal(0.4, 0.1, n).tolist()}

    results = {"done": {"references": refs, "critics": {"mlp": critic(5), "vlcm-head": critic(5)}},
               "begun": {"references": refs, "critics": {"mlp": critic(2)}}}
    out = stats.family_aggregates({"offroad": ["done", "begun"]}, results, ["mlp", "vlcm-head"], "mlp", 100, 3,
                                  tmp_path)["offroad"]
    assert out["tasks"] == ["done"] and out["tasks_waiting"] == ["begun"] and out["critics"] == ["mlp", "vlcm-head"]
    results["begun"]["critics"] = {"mlp": critic(5), "vlcm-head": critic(5)}
    out = stats.family_aggregates({"offroad": ["done", "begun"]}, results, ["mlp", "vlcm-head"], "mlp", 100, 3,
                                  tmp_path)["offroad"]
    assert out["tasks"] == ["done", "begun"] and out["tasks_waiting"] == [] and out["runs"] == 5


def test_aggregate_scores_iqm_mean_and_optimality_gap() -> None:
    """rliable's IQM, mean and optimality gap with CIs; an expert-level critic has a gap near 0."""
    rng = np.random.default_rng(0)
    scores = {"weak": rng.normal(0.4, 0.05, (5, 3)), "expert": rng.normal(1.0, 0.02, (5, 3))}
    out = stats.aggregate_scores(scores, reps=200)
    assert set(out["weak"]) == set(stats.AGGREGATES)
    assert out["weak"]["mean"].value == pytest.approx(scores["weak"].mean())
    assert out["weak"]["optimality_gap"].value == pytest.approx(np.mean(1 - np.minimum(scores["weak"], 1)))
    assert out["expert"]["optimality_gap"].high < 0.05 < out["weak"]["optimality_gap"].low
    assert stats.aggregate_iqm(scores, reps=200)["weak"] == out["weak"]["iqm"]


def summaries(curves: np.ndarray, key: str = "eval/team_return") -> list[dict]:
    """``summary.json``-like entries of seeds whose curves are the rows of ``curves``."""
    return [{"seed": i, "wall_s": 1.0,
             "curve": [{"frames": 100 * (j + 1), key: float(v)} for j, v in enumerate(row)]}
            for i, row in enumerate(curves)]


def test_still_climbing_compares_the_last_quarter_with_the_one_before() -> None:
    rng = np.random.default_rng(0)
    rising = np.linspace(0, 10, 16) + rng.normal(0, 0.3, (5, 16))
    flat = np.concatenate([np.linspace(0, 10, 8), np.full(8, 10.0)]) + rng.normal(0, 0.3, (5, 16))
    assert stats.still_climbing(rising).low > 0
    assert stats.still_climbing(flat).low <= 0  # levelled off: not climbing
    assert stats.still_climbing(rising[:, :6]) is None  # too few points to tell


def test_the_verdict_rests_on_auc_where_the_from_scratch_critic_is_still_climbing() -> None:
    """mlp-obs still rising at the budget, or too noisy to show it has levelled off: the verdict ranks by AUC
    (here a tie on the final return would become a win for the critic that got there first); levelled off
    (its gain's CI below 5% of the expert's margin): by the final return."""
    rng = np.random.default_rng(1)
    x = np.linspace(0, 1, 16)
    early = 10 * np.minimum(x / 0.3, 1.0) + rng.normal(0, 0.2, (5, 16))  # reaches 10 early, stays
    slow = 10 * x + rng.normal(0, 0.2, (5, 16))  # reaches 10 at the budget, still rising
    refs = {"random": 0.0, "expert": 12.0}
    climbing = stats.task_statistics({"vlcm-head": summaries(early), "mlp-obs": summaries(slow)}, refs,
                                     "eval/team_return", [], 1, 0.05)
    assert climbing["critics"]["mlp-obs"]["climbing"] and not climbing["critics"]["vlcm-head"]["climbing"]
    assert climbing["basis"]["measure"] == "auc" and "still climbing" in climbing["basis"]["text"]
    assert climbing["verdict"]["winner"] == "vlcm-head"
    levelled = stats.task_statistics({"vlcm-head": summaries(early), "mlp-obs": summaries(early[::-1])}, refs,
                                     "eval/team_return", [], 1, 0.05)
    assert levelled["basis"]["measure"] == "final" and "levelled off" in levelled["basis"]["text"]
    noisy = early + rng.normal(0, 6, (5, 16))  # no rise shown, but too noisy to show it has levelled off
    unsettled = stats.task_statistics({"vlcm-head": summaries(early), "mlp-obs": summaries(noisy)}, refs,
                                      "eval/team_return", [], 1, 0.05)
    gain = unsettled["critics"]["mlp-obs"]["last_quarter_gain"]
    assert gain["low"] <= 0 < stats.LEVEL_TOLERANCE * 12 < gain["high"]
    assert unsettled["basis"]["measure"] == "auc" and "not shown to have levelled off" in unsettled["basis"]["text"]


def test_no_verdict_while_a_planned_critic_lacks_seeds() -> None:
    rng = np.random.default_rng(2)
    good, bad = 10 + rng.normal(0, 0.2, (5, 8)), 1 + rng.normal(0, 0.2, (5, 8))
    refs = {"random": 0.0, "expert": 12.0}
    runs = {"vlcm-head": summaries(good), "mlp": summaries(bad)}
    whole = stats.task_statistics(runs, refs, "eval/team_return", [], 1, 0.05,
                                  planned={"vlcm-head": 5, "mlp": 5})
    assert whole["verdict"]["winner"] == "vlcm-head"
    partial = stats.task_statistics({**runs, "mlp": summaries(bad[:3])}, refs, "eval/team_return", [], 1, 0.05,
                                    planned={"vlcm-head": 5, "mlp": 5, "mlp-obs": 5})
    assert partial["verdict"]["kind"] == "seeds" and "mlp 3 of 5" in partial["verdict"]["text"]
    assert "mlp-obs 0 of 5" in partial["verdict"]["text"]


def test_value_quality_is_each_runs_median_over_its_iterations() -> None:
    """One iteration whose realised returns barely vary gives an explained variance far below 0 (RWARE's
    sparse rewards); the run's value quality is its median, which that iteration does not move."""
    runs = summaries(np.ones((3, 8)))
    for run in runs:
        for j, point in enumerate(run["curve"]):
            point["train/value_ev_mc"] = -500.0 if j == 0 else 0.6
        run["curve"][1]["train/value_ev_mc"] = float("nan")  # no episode ended in that batch
    out = stats.task_statistics({"mlp": runs}, {"random": 0.0, "expert": 2.0}, "eval/team_return",
                                ["train/value_ev_mc"], 1, 0.05)
    assert out["critics"]["mlp"]["value_quality"]["train/value_ev_mc"]["per_seed"] == [0.6, 0.6, 0.6]
