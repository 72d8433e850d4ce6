"""Statistics of the critic results.

- Critic comparison (``compare``): per task, Student-t CIs over seeds and paired t-tests between critics
  (Holm-corrected; a bootstrap cannot hold its level over 3 to 5 seeds), and across tasks the ``rliable``
  aggregates (Agarwal et al., 2021): interquartile mean with stratified-bootstrap 95% CIs, probability of
  improvement, performance profiles. Scores are normalised per task as ``(score - random) / (expert -
  random)``: 0 is the random policy's return, 1 the zero-noise scripted expert's.
- Value estimation (``evaluate-critic``): figures computed on clips that come in correlated groups (the clips
  of one episode share its policy level, start and terrain) get a cluster (episode) bootstrap:
  :func:`cluster_bootstrap` resamples whole clusters with replacement and recomputes every statistic on the
  rows of the drawn clusters; the interval is the percentile interval of those replicates
  (``scipy.stats.bootstrap`` resamples rows only, hence this helper). It and :func:`format_with_ci` live in
  the core's :mod:`marl_vlcm.metrics` (``evaluate-critic`` computes them, and the core never imports this
  wing); they are re-exported here.
"""

from __future__ import annotations

import contextlib
import warnings
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

# the core's cluster bootstrap and its text, re-exported (module docstring)
from marl_vlcm.metrics import cluster_bootstrap, cluster_indices, cluster_resamples, format_with_ci  # noqa: F401

CONFIDENCE = 0.95


@dataclass
class Interval:
    """A point estimate and its 95% confidence interval."""

    value: float
    low: float
    high: float

    def text(self, digits: int = 2) -> str:
        return f"{self.value:.{digits}f} [{self.low:.{digits}f}, {self.high:.{digits}f}]"


def bootstrap_mean(samples: np.ndarray, reps: int = 2000, seed: int = 0) -> Interval:
    """Mean over axis 0 (seeds) of ``samples`` ``[n]`` or ``[n, k]`` with a percentile-bootstrap 95% CI
    (resampling seeds); with one seed the interval is the point itself."""
    samples = np.asarray(samples, np.float64)
    mean = np.nanmean(samples, 0)
    if samples.shape[0] < 2:
        return Interval(mean, mean, mean)
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, samples.shape[0], size=(reps, samples.shape[0]))
    means = np.nanmean(samples[idx], 1)
    alpha = (1 - CONFIDENCE) / 2
    return Interval(mean, np.nanquantile(means, alpha, 0), np.nanquantile(means, 1 - alpha, 0))


def welch_difference(a: Sequence[float], b: Sequence[float]) -> Interval:
    """``mean(a) - mean(b)`` of unpaired scores with Welch's 95% t-interval (unequal variances)."""
    from scipy.stats import ttest_ind

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    ci = ttest_ind(a, b, equal_var=False).confidence_interval(CONFIDENCE)
    return Interval(float(a.mean() - b.mean()), float(ci.low), float(ci.high))


def curve_matrix(curves: list[list[dict]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(frames [k], values [seeds, k])`` of ``key`` over the points every curve has (the shortest run's)."""
    points = [[(p["frames"], p.get(key, np.nan)) for p in c if key in p] for c in curves]
    length = min(len(p) for p in points) if points else 0
    if length == 0:
        return np.zeros(0), np.zeros((len(curves), 0))
    frames = np.array([f for f, _ in points[0][:length]], np.float64)
    return frames, np.array([[v for _, v in p[:length]] for p in points], np.float64)


def area_under_curve(frames: np.ndarray, values: np.ndarray) -> np.ndarray:
    """Per row, the trapezoidal area under ``values`` over ``frames`` divided by the frames spanned: the
    mean return over training (one point: that point)."""
    values = np.atleast_2d(values)
    if len(frames) < 2:
        return values[:, 0] if values.shape[1] else np.full(values.shape[0], np.nan)
    trapezoid = getattr(np, "trapezoid", None) or np.trapz  # numpy < 2 names it trapz
    return trapezoid(values, frames, axis=1) / (frames[-1] - frames[0])


def frames_to(frames: np.ndarray, values: np.ndarray, threshold: float) -> list[float | None]:
    """Per row, the frames of the first point at or above ``threshold`` (``None``: never)."""
    out: list[float | None] = []
    for row in np.atleast_2d(values):
        hit = np.flatnonzero(np.isfinite(row) & (row >= threshold))
        out.append(float(frames[hit[0]]) if hit.size else None)
    return out


def normalise(scores: np.ndarray, random: float, expert: float) -> np.ndarray:
    """``(score - random) / (expert - random)``; NaN where the expert does not beat the random policy."""
    span = expert - random
    if not np.isfinite(span) or span <= 1e-9:
        return np.full_like(np.asarray(scores, np.float64), np.nan)
    return (np.asarray(scores, np.float64) - random) / span


# -- paired contrasts: Student's t, Holm, censored thresholds ---------------------------------------------

@dataclass
class Contrast:
    """A paired difference ``mean(a - b)`` over the seeds both sides share, its 95% t-interval, the paired
    t-test's p-value of no difference, the standard error of the mean difference, and (after
    :func:`correct_contrasts`) that p-value Holm-adjusted and the family-wise interval."""

    value: float
    low: float
    high: float
    p_value: float
    seeds: int
    se: float = 0.0
    p_holm: float | None = None
    family_low: float | None = None
    family_high: float | None = None

    def text(self, digits: int = 2) -> str:
        holm = "" if self.p_holm is None else f", Holm p {self.p_holm:.3f}"
        return (f"{self.value:+.{digits}f} [{self.low:+.{digits}f}, {self.high:+.{digits}f}] "
                f"({self.seeds} paired seeds{holm})")


def t_interval(samples: np.ndarray) -> Interval:
    """Mean over axis 0 (seeds) of ``samples`` ``[n]`` or ``[n, k]`` with its Student-t 95% CI
    (``mean +- t_{n-1} sd / sqrt(n)``, NaNs left out per column). Over 3 to 5 seeds a percentile bootstrap
    of the mean under-covers (its resamples never spread wider than the seeds); the t-interval holds its
    level when the seeds' scores are near normal. With one seed the interval is the point itself."""
    from scipy.stats import t as student

    samples = np.asarray(samples, np.float64)
    n = np.sum(np.isfinite(samples), 0)
    with np.errstate(invalid="ignore", divide="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # an all-NaN column: NaN, said by the value
        mean = np.nanmean(samples, 0)
        half = student.ppf(0.5 + CONFIDENCE / 2, np.maximum(n - 1, 1)) * np.nanstd(samples, 0, ddof=1) / np.sqrt(n)
    half = np.where(n >= 2, half, 0.0)
    return Interval(mean, mean - half, mean + half)


def paired_contrast(a: Sequence[float], b: Sequence[float]) -> Contrast:
    """``mean(a - b)`` of paired per-seed scores (``a[i]``, ``b[i]`` from seed ``i``) with its 95%
    t-interval and the two-sided paired t-test of ``mean = 0`` (the CI excludes 0 exactly when p < 0.05).
    A bootstrap cannot test at 3 to 5 seeds: every resample of differences that share a sign keeps that
    sign, so its p-value sits at its floor under no effect for 2 of the 2^n sign patterns (1 in 4 at 3
    seeds); the t-test holds its level there (``marl-vlcm contrast-level``). Pairs with a NaN side are
    dropped; with fewer than 2 pairs, or differences all equal, the interval is the point and the p-value 1
    (0 where they are all equal and not 0)."""
    from scipy.stats import ttest_1samp

    a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
    if a.shape != b.shape or a.ndim != 1:
        raise ValueError(f"paired scores need two 1-d arrays of one length, got shapes {a.shape} and {b.shape}")
    d = (a - b)[np.isfinite(a) & np.isfinite(b)]
    n = len(d)
    point = float(d.mean()) if n else float("nan")
    if n < 2 or np.ptp(d) == 0:
        p = 1.0 if n < 2 or point == 0 else 0.0
        return Contrast(point, point, point, p, n)
    interval = t_interval(d)
    return Contrast(point, float(interval.low), float(interval.high), float(ttest_1samp(d, 0.0).pvalue), n,
                    float(d.std(ddof=1) / np.sqrt(n)))


def family_interval(contrast: Contrast, family: int, alpha: float = 1 - CONFIDENCE) -> tuple[float, float]:
    """The Bonferroni t-interval of ``contrast`` at level ``1 - alpha / family``: the intervals of a family
    of ``family`` contrasts all cover their true differences together with probability ``1 - alpha``. It
    excludes 0 exactly when ``family`` x the p-value is below ``alpha``; Holm, which steps down, declares
    every such contrast and may declare more."""
    from scipy.stats import t as student

    if contrast.seeds < 2:
        return contrast.value, contrast.value
    half = float(student.ppf(1 - alpha / (2 * family), contrast.seeds - 1)) * contrast.se
    return contrast.value - half, contrast.value + half


def holm(contrasts: dict[str, Contrast], alpha: float = 1 - CONFIDENCE) -> dict[str, bool]:
    """Set each contrast's Holm-adjusted p-value (Holm, 1979: step-down over the family, so the chance of
    any false claim among them stays under ``alpha``) and return which differences it declares."""
    names = sorted(contrasts, key=lambda k: contrasts[k].p_value)
    m, running = len(names), 0.0
    for rank, name in enumerate(names):
        running = max(running, min(1.0, (m - rank) * contrasts[name].p_value))
        contrasts[name].p_holm = running
    return {name: contrasts[name].p_holm < alpha for name in contrasts}


def censored_frames_to(reached: Sequence[float | None], budget: float) -> dict[str, Any]:
    """Frames to a threshold as censored data: each seed's frames at the first point at or above it, or
    ``None`` (censored at ``budget``, the run's length). Returns the fraction of seeds that reach it and the
    Kaplan-Meier median over ALL seeds (with every censoring at the budget: the first frames by which at
    least half of the seeds have reached it), so the seeds that never reach it are not dropped: a number when
    at least half of them reach it, else ``None`` and "> budget"."""
    if not reached:
        return {"reached": 0, "seeds": 0, "fraction": float("nan"), "median": None, "median_text": "no runs"}
    times = sorted(float(t) for t in reached if t is not None)
    n = len(reached)
    half = (n + 1) // 2  # seeds that make at least half
    median = times[half - 1] if len(times) >= half else None
    text = f"{median:,.0f}" if median is not None else f"> {budget:,.0f}"
    return {"reached": len(times), "seeds": n, "fraction": len(times) / n, "median": median,
            "median_text": f"{text} ({len(times)}/{n} reach it)"}


def task_contrasts(entry: dict[str, Any], contrasts: Sequence[tuple[str, str, str]],
                   planned_seeds: int) -> dict[str, Any]:
    """The paired contrasts of one task (``entry``: :func:`task_statistics`): for each ``(name, a, b)``, the
    difference ``a - b`` of the final return and of the AUC over the seeds both critics ran
    (:func:`paired_contrast`). A contrast whose critics do not both have all ``planned_seeds`` seeds is
    listed as waiting, with no figure (no verdict on part of a pairing). Either side may be ``"best"``: the
    critic other than the other side with the highest mean on the task's verdict basis (``entry["basis"]``:
    the final return, or the AUC where the from-scratch critic has not levelled off), chosen after the fact,
    which the report says."""
    out: dict[str, Any] = {}
    critics = entry["critics"]
    basis = entry.get("basis", {}).get("measure", "final")

    def resolve(critic: str, other: str) -> str | None:
        if critic != "best":
            return critic
        others = [c for c in critics if c != other and len(critics[c]["seeds"]) >= planned_seeds]
        return max(others, key=lambda c: float(np.mean(critics[c][basis])), default=None)

    for name, a, b in contrasts:
        a, b = resolve(a, b), resolve(b, a)
        present = [c for c in (a, b) if c is not None and len(critics.get(c, {}).get("seeds", [])) >= planned_seeds]
        if len(present) < 2:
            out[name] = {"a": a, "b": b, "waiting": True}
            continue
        seeds = sorted(set(critics[a]["seeds"]) & set(critics[b]["seeds"]))
        row: dict[str, Any] = {"a": a, "b": b, "waiting": False, "seeds": seeds}
        for measure in ("final", "auc"):
            by_seed = [dict(zip(critics[c]["seeds"], critics[c][measure])) for c in (a, b)]
            row[measure] = paired_contrast([by_seed[0][k] for k in seeds], [by_seed[1][k] for k in seeds])
        out[name] = row
    return out


def correct_contrasts(tasks: dict[str, dict[str, Any]]) -> int:
    """Holm over every figure of every task's :func:`task_contrasts` (the report's family of claims): sets
    each one's ``p_holm``, ``declared`` and family-wise interval (:func:`family_interval`), and turns the
    :class:`Contrast` objects into dicts; returns the size of the family."""
    family = {(t, name, m): row[m] for t, rows in tasks.items() for name, row in rows.items()
              if not row["waiting"] for m in ("final", "auc")}
    declared = holm(family)
    for (t, name, m), contrast in family.items():
        contrast.family_low, contrast.family_high = family_interval(contrast, len(family))
        tasks[t][name][m] = {**asdict(contrast), "declared": declared[(t, name, m)]}
    return len(family)


# -- across tasks: rliable ------------------------------------------------------------------------------

@contextlib.contextmanager
def _seeded(seed: int):
    """Seed numpy's global generator for the block, then restore it: rliable 1.2 bootstraps from it (its
    ``random_state`` argument does not reach arch's draws)."""
    state = np.random.get_state()
    np.random.seed(seed)
    try:
        yield
    finally:
        np.random.set_state(state)


def _rliable():
    import warnings

    # arch (under rliable) warns that ``random_state`` will go, which rliable 1.2 passes on
    warnings.filterwarnings("ignore", message="random_state is deprecated", category=FutureWarning)
    from rliable import library, metrics

    return library, metrics


def aggregate_iqm(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, Interval]:
    """Interquartile mean over all (run, task) normalised scores of each critic (``[runs, tasks]``), with
    stratified-bootstrap 95% CIs (rliable): :func:`aggregate_scores`'s IQM."""
    return {k: v["iqm"] for k, v in aggregate_scores(scores, reps, seed).items()}


AGGREGATES = ("iqm", "mean", "optimality_gap")


def aggregate_scores(scores: dict[str, np.ndarray], reps: int = 2000, seed: int = 0) -> dict[str, dict[str, Interval]]:
    """Per critic (``scores``: ``[runs, tasks]`` normalised scores), rliable's interquartile mean, mean and
    optimality gap (the mean shortfall below the expert's 1) over all (run, task) scores, each with a
    stratified-bootstrap 95% CI (runs resampled within each task)."""
    library, metrics = _rliable()

    def figures(x: np.ndarray) -> np.ndarray:
        return np.array([metrics.aggregate_iqm(x), metrics.aggregate_mean(x), metrics.aggregate_optimality_gap(x)])

    with _seeded(seed):
        point, ci = library.get_interval_estimates(scores, figures, reps=reps, confidence_interval_size=CONFIDENCE)
    return {k: {name: Interval(float(point[k][i]), float(ci[k][0, i]), float(ci[k][1, i]))
                for i, name in enumerate(AGGREGATES)} for k in scores}


def probability_of_improvement(scores: dict[str, np.ndarray], baseline: str, reps: int = 1000,
                               seed: int = 0) -> dict[str, Interval]:
    """``P(X > baseline)`` of each other critic ``X`` (Mann-Whitney over runs, averaged over tasks), with
    stratified-bootstrap 95% CIs (rliable)."""
    library, metrics = _rliable()
    pairs = {f"{k},{baseline}": (scores[k], scores[baseline]) for k in scores if k != baseline}
    if not pairs:
        return {}
    with _seeded(seed):
        point, ci = library.get_interval_estimates(pairs, metrics.probability_of_improvement, reps=reps,
                                                   confidence_interval_size=CONFIDENCE)
    return {k.split(",")[0]: Interval(float(np.ravel(point[k])[0]), float(np.ravel(ci[k])[0]),
                                      float(np.ravel(ci[k])[1]))
            for k in pairs}


def plot_performance_profiles(scores: dict[str, np.ndarray], path, reps: int = 1000, seed: int = 0):
    """Performance profiles (fraction of runs with a normalised score above tau) with 95% bands (rliable)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from rliable import library, plot_utils

    from marl_vlcm.plots import save_figure

    finite = np.concatenate([v[np.isfinite(v)] for v in scores.values()])
    top = max(1.2, float(finite.max()) if finite.size else 1.2)
    taus = np.linspace(min(0.0, float(finite.min()) if finite.size else 0.0), top, 61)
    with _seeded(seed):
        profiles, cis = library.create_performance_profile(scores, taus, reps=reps)
    fig, ax = plt.subplots(figsize=(6, 4))
    plot_utils.plot_performance_profiles(profiles, taus, performance_profile_cis=cis, ax=ax,
                                         xlabel=r"normalised score $\tau$ (0 random, 1 expert)",
                                         labelsize="medium", ticklabelsize="small")
    ax.legend(fontsize=8)
    return save_figure(fig, path)


# -- who won ----------------------------------------------------------------------------------------------

MIN_SEEDS = 3  # fewest seeds per critic for a verdict: a t-interval over 2 seeds reaches 12.7 standard errors


@dataclass
class Verdict:
    """The outcome on one task: ``kind`` is ``winner``, ``tie``, ``nobody`` (no critic learned) or
    ``seeds`` (too few seeds for a CI); ``text`` says it in one line."""

    kind: str
    winner: str | None
    text: str


def verdict(scores: dict[str, list[float]], chance: float | None = None, margin: float = 0.0) -> Verdict:
    """Who won a task on per-seed ``scores`` of each critic.

    A critic *learned* when the lower end of the 95% t-interval of its mean score lies above
    ``chance + margin`` (``chance``: the random policy's return, else 0). No critic learned (also said
    with fewer seeds, when no run scores above that bar): nobody is named; fewer than ``MIN_SEEDS`` seeds
    of any critic otherwise: no verdict. Otherwise the best mean wins only when the 95% CI of its
    difference to the runner-up excludes 0 (paired t over seeds when both ran the same seeds, else Welch's);
    else it is a tie between them.
    """
    chance_text = "zero" if chance is None else f"the random policy's {chance:.2f}"
    floor = (0.0 if chance is None else chance) + margin
    means = {c: float(np.mean(v)) for c, v in scores.items()}
    ranked = sorted(scores, key=lambda c: -means[c])
    if all(not np.isfinite(x) or x <= floor for v in scores.values() for x in v):
        return Verdict("nobody", None, f"no critic learned: every run's score is at or below {chance_text} + margin "
                                       f"{margin:.2f} = {floor:.2f}")
    if min(len(v) for v in scores.values()) < MIN_SEEDS:
        best = ranked[0]
        seeds = ", ".join(f"{c} {len(v)}" for c, v in scores.items())
        return Verdict("seeds", None, f"no verdict: a verdict needs {MIN_SEEDS} seeds of every critic ({seeds}; "
                                      f"best mean {best}, {means[best]:.2f}; "
                                      f"{chance_text} + margin {margin:.2f} is the bar for learning)")
    intervals = {c: t_interval(np.asarray(v)) for c, v in scores.items()}
    learned = [c for c in ranked if intervals[c].low > floor]
    if not learned:
        spread = ", ".join(f"{c} {intervals[c].text()}" for c in ranked)
        return Verdict("nobody", None, f"no critic learned: every 95% CI reaches down to {chance_text} + margin "
                                       f"{margin:.2f} = {floor:.2f} ({spread})")
    best = ranked[0]
    if len(ranked) < 2:
        return Verdict("winner", best, f"{best} (the only critic): {intervals[best].text()}")
    second = ranked[1]
    if len(scores[best]) == len(scores[second]):  # the same seeds, in order: a paired difference
        diff = paired_contrast(scores[best], scores[second])
    else:
        diff = welch_difference(scores[best], scores[second])
    if diff.low > 0:
        return Verdict("winner", best, f"{best} wins: {diff.value:+.2f} over {second}, 95% CI [{diff.low:+.2f}, "
                                       f"{diff.high:+.2f}] excludes a tie")
    return Verdict("tie", None, f"tie: {best} ahead of {second} by {diff.value:+.2f}, 95% CI [{diff.low:+.2f}, "
                                f"{diff.high:+.2f}] includes 0")


# -- the critic comparison: per task and across tasks --------------------------------------------------

def threshold_90(expert: float | None, random: float | None) -> float | None:
    """90% of the expert's return (of its margin over the random policy's when it is not positive); ``None``
    without an expert better than the random policy."""
    if expert is None or random is None or not expert > random:
        return None
    return 0.9 * expert if expert > 0 else random + 0.9 * (expert - random)


# the from-scratch critics whose curve decides whether a task's budget let MAPPO level off, first present first
LEVEL_CRITICS = ("mlp-obs", "mlp")
MIN_LEVEL_POINTS = 8
# a curve has levelled off when the upper end of its last-quarter gain's CI lies below this share of the
# expert's margin over the random policy (a CI merely touching 0 shows no levelling off, only noise)
LEVEL_TOLERANCE = 0.05


def still_climbing(values: np.ndarray) -> Contrast | None:
    """Whether curves ``[seeds, points]`` still rise at the budget: the paired difference over seeds of the
    mean of the last quarter of the points minus that of the quarter before, with its 95% t-interval (climbing:
    the CI lies above 0). ``None`` with fewer than ``MIN_LEVEL_POINTS`` points."""
    points = values.shape[1] if values.ndim == 2 else 0
    if points < MIN_LEVEL_POINTS:
        return None
    quarter = points // 4
    last, before = values[:, -quarter:].mean(1), values[:, -2 * quarter:-quarter].mean(1)
    return paired_contrast(last, before)


def band(curves: list[list[dict]], key: str) -> dict[str, Any]:
    """The mean curve of ``key`` over seeds with its 95% t-band, on the points every curve has."""
    fx, fv = curve_matrix(curves, key)
    interval = t_interval(fv) if fv.shape[1] else None
    return {"frames": fx.tolist(), "mean": np.atleast_1d(interval.value).tolist() if interval else [],
            "low": np.atleast_1d(interval.low).tolist() if interval else [],
            "high": np.atleast_1d(interval.high).tolist() if interval else [], "n": len(curves)}


def task_statistics(runs: dict[str, list[dict]], references: dict[str, float | None], metric: str,
                    value_keys: Sequence[str], final_points: int, learn_margin: float,
                    sampled_metric: str | None = None, planned: dict[str, int] | None = None) -> dict[str, Any]:
    """Per critic (``runs``: critic -> the ``summary.json`` of each seed): the final return (the mean of
    the last ``final_points`` points of ``metric``; with ``sampled_metric``, that of the sampled policy too),
    AUC, frames to 90% of the expert and the value quality
    (each of ``value_keys``: its median over the run's iterations, since a batch whose realised returns
    barely vary, as under RWARE's sparse rewards, gives an explained variance far below 0 that would
    dominate a mean), each with a 95% CI over seeds; each curve's last-quarter gain
    (:func:`still_climbing`); the curves with bands; the :func:`verdict` (a critic learned above the random
    return + ``learn_margin`` x the expert's margin). The verdict reads the final return only where the first
    critic of ``LEVEL_CRITICS`` the task ran has levelled off at the budget (its gain's CI below
    ``LEVEL_TOLERANCE`` x the expert's margin); where it is still climbing, or its curve is too noisy to tell,
    the AUC (sample efficiency): the final return would rank a race that may not have ended (``basis`` says
    which and why). Without references (no margin) a curve counts as levelled off unless it climbs. With
    ``planned`` (critic -> its planned seeds), a task where some planned critic has fewer finished seeds
    gets no verdict yet: a ranking of the critics that happen to be finished says nothing of the others."""
    expert, random = references["expert"], references["random"]
    threshold = threshold_90(expert, random)
    has_margin = expert is not None and random is not None and expert > random
    tolerance = LEVEL_TOLERANCE * (expert - random) if has_margin else 0.0
    entry: dict[str, Any] = {"references": references, "threshold_90": threshold, "critics": {}, "curves": {}}
    finals: dict[str, list[float]] = {}
    aucs: dict[str, list[float]] = {}
    for critic, summaries in runs.items():
        curves = [s["curve"] for s in summaries]
        x, values = curve_matrix(curves, metric)
        final = np.nanmean(values[:, -final_points:], 1) if values.shape[1] else np.full(len(curves), np.nan)
        auc = area_under_curve(x, values) if values.shape[1] else np.full(len(curves), np.nan)
        reach = frames_to(x, values, threshold) if threshold is not None else [None] * len(curves)
        budget = float(x[-1]) if len(x) else float("nan")
        quality = {}
        for key in value_keys:
            per_seed = [np.median([p[key] for p in c if key in p and np.isfinite(p[key])] or [np.nan]) for c in curves]
            quality[key] = {"per_seed": [float(v) for v in per_seed],
                            **asdict(t_interval(np.asarray(per_seed)))}
        finals[critic] = [float(v) for v in final]
        aucs[critic] = [float(v) for v in auc]
        climbing = still_climbing(values) if values.shape[1] else None
        sampled = np.full(len(curves), np.nan)
        if sampled_metric is not None:  # the sampled policy's final return, beside the deterministic one
            _, sampled_values = curve_matrix(curves, sampled_metric)
            if sampled_values.shape[1]:
                sampled = np.nanmean(sampled_values[:, -final_points:], 1)
        entry["critics"][critic] = {
            "seeds": [s["seed"] for s in summaries], "final": finals[critic],
            "final_ci": asdict(t_interval(final)),
            "final_sampled": [float(v) for v in sampled], "final_sampled_ci": asdict(t_interval(sampled)),
            "auc": [float(v) for v in auc], "auc_ci": asdict(t_interval(auc)),
            "frames_to_90": reach, "frames_to_90_censored": censored_frames_to(reach, budget),
            "value_quality": quality, "wall_s": [s["wall_s"] for s in summaries],
            "last_quarter_gain": asdict(climbing) if climbing is not None else None,
            "climbing": climbing is not None and climbing.low > 0,
            "levelled": climbing is not None and (climbing.high < tolerance if has_margin else climbing.low <= 0)}
        entry["curves"][critic] = {key: band(curves, key) for key in (metric, *value_keys)}
    margin = learn_margin * (expert - random) if has_margin else 0.0
    reference = next((c for c in LEVEL_CRITICS if c in runs), None)
    ref = entry["critics"][reference] if reference is not None else None
    if ref is not None and ref["last_quarter_gain"] is not None and (ref["climbing"] or not ref["levelled"]):
        gain = Contrast(**ref["last_quarter_gain"])
        state, why = ("is still climbing", "") if ref["climbing"] else (
            "is not shown to have levelled off", f"; level needs the CI below {tolerance:.2f}, "
                                                 f"{LEVEL_TOLERANCE:.0%} of the expert's margin over random")
        entry["basis"] = {"measure": "auc", "reference": reference,
                          "text": f"on AUC: {reference} {state} at the budget (last quarter minus the one before: "
                                  f"{gain.text()}{why}), so the final return could rank an unfinished race"}
        entry["verdict"] = asdict(verdict(aucs, chance=random, margin=margin))
    else:
        if reference is None:
            why = f"no from-scratch critic ({', '.join(LEVEL_CRITICS)}) to tell whether the budget levels off"
        elif entry["critics"][reference]["last_quarter_gain"] is None:
            why = f"levelling off not tested ({reference}'s curve has fewer than {MIN_LEVEL_POINTS} points)"
        else:
            gain = Contrast(**entry["critics"][reference]["last_quarter_gain"])
            why = f"{reference} has levelled off (last quarter minus the one before: {gain.text()}, " + (
                f"a CI below {tolerance:.2f}, {LEVEL_TOLERANCE:.0%} of the expert's margin over random)" if has_margin
                else "not climbing; no references to size a tolerance)")
        entry["basis"] = {"measure": "final", "reference": reference, "text": f"on the final return: {why}"}
        entry["verdict"] = asdict(verdict(finals, chance=random, margin=margin))
    missing = {c: (len(runs.get(c, [])), n) for c, n in (planned or {}).items() if len(runs.get(c, [])) < n}
    if missing:
        seeds = ", ".join(f"{c} {done} of {n}" for c, (done, n) in missing.items())
        entry["verdict"] = asdict(Verdict("seeds", None, f"no verdict yet: a verdict needs every critic's planned "
                                                         f"seeds ({seeds} finished)"))
    return entry


def family_aggregates(families: dict[str, list[str]], results: dict[str, Any], critics: Sequence[str],
                      baseline: str, reps: int, min_runs: int, plot_dir) -> dict[str, Any]:
    """Per world family (``families``: family -> task names; ``results``: task -> :func:`task_statistics`):
    rliable IQM, mean and optimality gap of the normalised final return and AUC, probability of improvement
    over ``baseline`` and a performance-profile plot ``profiles_<family>.png`` in ``plot_dir``. Tasks without
    an expert better than the random policy are left out. On a partial grid only the tasks where every critic
    with runs in the family has ``min_runs`` count, when there are any (``tasks_waiting``: the rest), so a task
    that has just begun does not push every critic out; a critic with fewer than ``min_runs`` runs on a
    counted task is left out (a bootstrap over fewer seeds gives intervals that mean nothing)."""
    from pathlib import Path

    def count(task: str, critic: str) -> int:
        return len(results[task]["critics"].get(critic, {}).get("final", []))

    out: dict[str, Any] = {}
    for family, members in families.items():
        usable = [t for t in members if results[t]["references"]["expert"] is not None
                  and np.isfinite(normalise(np.zeros(1), results[t]["references"]["random"],
                                            results[t]["references"]["expert"])).all()]
        if not usable:
            out[family] = {"note": "no task with an expert better than the random policy: nothing to normalise"}
            continue
        with_runs = [c for c in critics if any(count(t, c) for t in usable)]
        complete = [t for t in usable if all(count(t, c) >= min_runs for c in with_runs)]
        waiting = [t for t in usable if complete and t not in complete]
        usable = complete or usable
        ready = [c for c in critics if all(count(t, c) >= min_runs for t in usable)]
        if not ready:
            out[family] = {"note": f"no critic has {min_runs} runs on every task of this family yet"}
            continue
        runs = min(count(t, c) for t in usable for c in ready)
        entry: dict[str, Any] = {"tasks": list(usable), "tasks_waiting": waiting, "critics": ready, "runs": runs}
        for measure in ("final", "auc"):
            scores = {c: np.stack([normalise(np.asarray(results[t]["critics"][c][measure][:runs]),
                                             results[t]["references"]["random"], results[t]["references"]["expert"])
                                   for t in usable], 1) for c in ready}
            entry[measure] = {"scores": {c: v.tolist() for c, v in scores.items()}}
            figures = aggregate_scores(scores, reps)
            for name in AGGREGATES:
                entry[measure][name] = {c: asdict(v[name]) for c, v in figures.items()}
            if baseline in scores:
                improvement = probability_of_improvement(scores, baseline, reps)
                entry[measure]["probability_of_improvement"] = {c: asdict(v) for c, v in improvement.items()}
            if measure == "final":
                path = plot_performance_profiles(scores, Path(plot_dir) / f"profiles_{family}.png",
                                                 reps=min(reps, 1000))
                entry["profiles_plot"] = path.name
        out[family] = entry
    return out


def improvement_text(p: dict[str, float]) -> str:
    """What a probability-of-improvement interval over the baseline says."""
    if p["low"] > 0.5:
        return "better than mlp (CI above 0.5)"
    if p["high"] < 0.5:
        return "worse than mlp (CI below 0.5)"
    return "no difference shown (CI includes 0.5)"


def intervals_separate(a: Sequence[float], b: Sequence[float]) -> bool:
    """Whether two ``(lo, hi)`` intervals are disjoint (NaN bounds never separate)."""
    a_lo, a_hi = a
    b_lo, b_hi = b
    if not all(np.isfinite([a_lo, a_hi, b_lo, b_hi])):
        return False
    return bool(a_hi < b_lo or b_hi < a_lo)
