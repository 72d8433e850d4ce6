"""``marl-vlcm contrast-level``: how often each CI method of the critic comparison claims a difference that is
not there, over 3 and 5 seeds.

Simulates paired per-seed differences with no effect (normal; heavy-tailed: Laplace; skewed: a centred
exponential) and counts how often the 95% interval excludes 0: the paired t-test of ``stats.paired_contrast``
(what ``compare`` reports), the BCa and the percentile bootstrap (``scipy.stats.bootstrap``) and the
studentised bootstrap (bootstrap-t, with how often its interval is unbounded); a method
that holds its level does so 5% of the time. Then the coverage of one critic's mean (``stats.t_interval``
against ``stats.bootstrap_mean``), and the t-test's power at a true difference of 1 and 2 standard deviations.

Run: ``marl-vlcm contrast-level`` (about a minute; writes benchmarks/results/contrast_level.json).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import numpy as np

from marl_vlcm.experiments import stats
from marl_vlcm.experiments.results import machine, write_results
from marl_vlcm.validation import check_positive


@dataclass
class ContrastLevelConfig:
    """Attributes:
        sims: simulated contrasts per condition.
        bootstrap_resamples: bootstrap resamples per contrast.
    """

    sims: int = 4000
    bootstrap_resamples: int = 2000


def validate(cfg: ContrastLevelConfig) -> None:
    """Refuse counts that are not positive."""
    check_positive("sims", cfg.sims, "int")
    check_positive("bootstrap_resamples", cfg.bootstrap_resamples, "int")


DRAWS = {"normal": lambda rng, size: rng.normal(size=size),
         "laplace": lambda rng, size: rng.laplace(size=size),
         "exponential-1": lambda rng, size: rng.exponential(size=size) - 1.0}


def bootstrap_excludes_zero(d: np.ndarray, method: str, resamples: int, seed: int) -> np.ndarray:
    """Per row of ``d`` ``[sims, n]``: whether scipy's 95% bootstrap CI of the mean (``method``) excludes 0."""
    from scipy.stats import bootstrap

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")  # degenerate resamples of 3 differences
        ci = bootstrap((d,), np.mean, axis=-1, vectorized=True, method=method, n_resamples=resamples,
                       random_state=seed).confidence_interval
    return (ci.low > 0) | (ci.high < 0)


def studentised_bootstrap(d: np.ndarray, resamples: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """Per row of ``d`` ``[sims, n]``: whether the 95% studentised (bootstrap-t) interval of the mean excludes
    0, and whether it is unbounded. A resample of one repeated difference has no spread, so its t is infinite;
    over 3 seeds such resamples exceed 2.5% and the interval has no upper or lower end."""
    n = d.shape[1]
    x = d[:, np.random.default_rng(seed).integers(0, n, size=(resamples, n))]  # [sims, resamples, n]
    mean, se = d.mean(1), d.std(1, ddof=1) / np.sqrt(n)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_star = (x.mean(2) - mean[:, None]) / (x.std(2, ddof=1) / np.sqrt(n))
        t_star = np.nan_to_num(t_star, nan=0.0, posinf=np.inf, neginf=-np.inf)  # 0/0: the resample is the sample
        low = mean - np.quantile(t_star, 0.975, axis=1) * se  # quantiles between infinite t's are NaN: unbounded
        high = mean - np.quantile(t_star, 0.025, axis=1) * se
    return (low > 0) | (high < 0), ~(np.isfinite(low) & np.isfinite(high))


def run(cfg: ContrastLevelConfig) -> dict:
    """Simulate every condition and write ``benchmarks/results/contrast_level.json``; its figures."""
    validate(cfg)
    args = cfg
    rng = np.random.default_rng(0)
    out: dict = {"machine": machine(), "sims": args.sims, "bootstrap_resamples": args.bootstrap_resamples,
                 "false_positive": {},
                 "coverage_of_a_mean": {}, "t_test_power": {},
                 "studentised_bootstrap_power": {}}
    for seeds in (3, 5):
        for name, draw in DRAWS.items():
            d = draw(rng, (args.sims, seeds))
            t_claims = np.array([stats.paired_contrast(row, np.zeros(seeds)).p_value < 0.05 for row in d])
            rates = {"paired t-test": float(t_claims.mean())}
            for method in ("BCa", "percentile"):
                excluded = bootstrap_excludes_zero(d, method, args.bootstrap_resamples, 0)
                rates[f"{method} bootstrap"] = float(excluded.mean())
            excludes, unbounded = studentised_bootstrap(d, args.bootstrap_resamples, 0)
            rates["studentised bootstrap"] = float(excludes.mean())
            rates["studentised bootstrap unbounded"] = float(unbounded.mean())
            out["false_positive"][f"{seeds} seeds, {name}"] = rates
            print(f"{seeds} seeds, {name:14s} claims a difference that is not there: "
                  + ", ".join(f"{k} {v:.1%}" for k, v in rates.items()))
        scores = rng.normal(size=(args.sims, seeds))
        t_cover = np.mean([(lambda i: i.low <= 0 <= i.high)(stats.t_interval(x)) for x in scores])
        boot_cover = np.mean([(lambda i: i.low <= 0 <= i.high)(stats.bootstrap_mean(x, args.bootstrap_resamples, k))
                              for k, x in enumerate(scores)])
        out["coverage_of_a_mean"][f"{seeds} seeds"] = {"t-interval": float(t_cover),
                                                       "percentile bootstrap": float(boot_cover)}
        print(f"{seeds} seeds: a 95% CI of one critic's mean covers it: t-interval {t_cover:.1%}, "
              f"percentile bootstrap {boot_cover:.1%}")
        for effect in (1.0, 2.0):
            d = rng.normal(effect, 1.0, (args.sims, seeds))
            power = float(np.mean([stats.paired_contrast(row, np.zeros(seeds)).p_value < 0.05 for row in d]))
            boot_t = float(studentised_bootstrap(d, args.bootstrap_resamples, 0)[0].mean())
            out["t_test_power"][f"{seeds} seeds, {effect:g} sd"] = power
            out["studentised_bootstrap_power"][f"{seeds} seeds, {effect:g} sd"] = boot_t
            print(f"{seeds} seeds: a difference of {effect:g} sd is found {power:.1%} of the time by the t-test, "
                  f"{boot_t:.1%} by the studentised bootstrap")
    print(f"wrote {write_results('contrast_level', out)}")
    return out


def register_configs() -> None:
    """Store :class:`ContrastLevelConfig` as Hydra's ``contrast-level`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="contrast-level", node=ContrastLevelConfig)
