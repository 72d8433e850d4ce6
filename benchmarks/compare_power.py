"""Seeds per cell for a powered critic comparison, from the variances of a finished ``marl-vlcm compare`` grid.

For each Offroad task, critic and MAPPO seed of the grid (kept summaries under ``--runs``), the normalised
area under the evaluation curve (``eval_sampled/team_return``, the sampled policy, and ``eval/team_return``,
the deterministic one): the mean return over training, 0 at the task's random policy and 1 at its expert
(the grid's ``references``). Pooled per seed: the mean over the tasks. For each contrast, the paired
differences of the pooled scores over seeds give its standard deviation ``sd``, and from it the seeds that
give 80% power

- to detect a difference of ``--delta`` with a two-sided paired t-test at ``--alpha`` / ``--contrasts``
  (Holm's first step over the primary contrasts), and
- to declare equivalence within ``+-delta`` by TOST (two one-sided t-tests, each at that level) when the
  true difference is 0,

by the noncentral t distribution; also at the upper 90% confidence bound of ``sd`` (an sd from 5 seeds is
itself uncertain). Writes ``benchmarks/results/compare_power.json``.

``python benchmarks/compare_power.py`` (reads ``benchmarks/runs/compare-paper``); ``--plateaus FILE`` (JSON,
task -> return) puts 1 at each task's reference plateau instead of its expert, as the pre-registered
comparison normalises (``docs/compare.md``).
"""

from __future__ import annotations

import argparse
import gzip
import json
import sys
from pathlib import Path

import numpy as np
from scipy import stats as sps

from marl_vlcm.experiments.stats import area_under_curve, normalise

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
ENDPOINTS = {"sampled": "eval_sampled/team_return", "deterministic": "eval/team_return"}
CONTRASTS = [("vlcm-head", "mlp-pretrained"), ("vlcm-lora", "mlp-pretrained"), ("mlp-pretrained", "mlp-obs"),
             ("vlcm-frozen", "mlp-pretrained-frozen")]


def read_summary(run: Path) -> dict:
    path = run / "summary.json"
    if not path.exists():
        path = run / "summary.json.gz"
    opener = gzip.open if path.suffix == ".gz" else open
    with opener(path, "rt") as handle:
        return json.load(handle)


def normalised_auc(curve: list[dict], key: str, random: float, expert: float) -> float:
    """The trapezoidal mean of ``key`` over the curve's evaluation points (the comparison's AUC), 0 at
    ``random``, 1 at ``expert``."""
    points = [(p["frames"], p[key]) for p in curve if key in p]
    frames, values = np.array([f for f, _ in points], float), np.array([v for _, v in points], float)
    return float(normalise(area_under_curve(frames, values), random, expert)[0])


def paired_t_power(n: int, effect: float, alpha: float) -> float:
    """Power of a two-sided paired t-test on ``n`` pairs at standardised effect ``effect``."""
    df, nc = n - 1, effect * np.sqrt(n)
    crit = sps.t.ppf(1 - alpha / 2, df)
    return float(sps.nct.sf(crit, df, nc) + sps.nct.cdf(-crit, df, nc))


def tost_power(n: int, margin: float, alpha: float) -> float:
    """Power of TOST at standardised margin ``margin`` on ``n`` pairs when the true difference is 0: both
    one-sided tests reject, i.e. |t| < margin sqrt(n) - t_crit (the usual approximation, exact as n grows)."""
    df = n - 1
    crit = sps.t.ppf(1 - alpha, df)
    bound = margin * np.sqrt(n) - crit
    return float(max(0.0, 2 * sps.t.cdf(bound, df) - 1))


def seeds_for(power, target: float = 0.8, most: int = 1000) -> int | None:
    return next((n for n in range(3, most) if power(n) >= target), None)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=Path, default=ROOT / "benchmarks" / "runs" / "compare-paper")
    parser.add_argument("--results", type=Path,
                        default=ROOT / "benchmarks" / "results" / "compare-paper" / "results.json")
    parser.add_argument("--delta", type=float, default=0.05)
    parser.add_argument("--alpha", type=float, default=0.05)
    parser.add_argument("--contrasts", type=int, default=4)
    parser.add_argument("--plateaus", type=Path, default=None, help="JSON: task -> the return that scores 1")
    args = parser.parse_args()
    results = json.loads(args.results.read_text())
    tasks = [t for t, entry in results["tasks"].items() if entry["env"].startswith("offroad")]
    plateaus = json.loads(args.plateaus.read_text()) if args.plateaus else {}
    if missing := [t for t in tasks if args.plateaus and t not in plateaus]:
        raise SystemExit(f"--plateaus {args.plateaus} has no plateau for {', '.join(missing)}")
    level = args.alpha / args.contrasts
    out = {"command": " ".join(sys.argv), "tasks": tasks, "delta": args.delta, "alpha": args.alpha,
           "level": level, "scored_1_at": plateaus or "expert", "endpoints": {}}
    for name, key in ENDPOINTS.items():
        scores: dict[str, np.ndarray] = {}
        for critic in {c for pair in CONTRASTS for c in pair}:
            rows = []
            for task in tasks:
                refs = results["tasks"][task]["references"]
                seeds = sorted(p.name for p in (args.runs / task / critic).glob("seed*"))
                top = plateaus.get(task, refs["expert"])
                rows.append([normalised_auc(read_summary(args.runs / task / critic / s)["curve"], key,
                                            refs["random"], top) for s in seeds])
            scores[critic] = np.array(rows)  # [task, seed]
        entry = {}
        for a, b in CONTRASTS:
            pooled = (scores[a] - scores[b]).mean(0)  # per seed, over the tasks
            sd = float(pooled.std(ddof=1))
            # the sd from few seeds is itself uncertain: also its upper 90% confidence bound (chi-square)
            upper = sd * float(np.sqrt((len(pooled) - 1) / sps.chi2.ppf(0.1, len(pooled) - 1)))
            row = {"seeds": len(pooled), "mean": float(pooled.mean()), "sd": sd, "sd_upper90": upper}
            for label, value in (("", sd), ("_at_sd_upper90", upper)):
                effect = args.delta / value
                row[f"seeds_superiority{label}"] = seeds_for(lambda n, e=effect: paired_t_power(n, e, level))
                row[f"seeds_tost{label}"] = seeds_for(lambda n, e=effect: tost_power(n, e, level))
            entry[f"{a} - {b}"] = row
            print(f"{name:13s} {a} - {b}: {row['mean']:+.3f}, sd {sd:.3f} (upper 90% {upper:.3f}) over "
                  f"{len(pooled)} seeds; seeds for 80% power at +-{args.delta}: t-test {row['seeds_superiority']} "
                  f"({row['seeds_superiority_at_sd_upper90']}), TOST {row['seeds_tost']} "
                  f"({row['seeds_tost_at_sd_upper90']})")
        out["endpoints"][name] = entry
    print(f"wrote {write_results('compare_power' + ('_plateaus' if plateaus else ''), out)}")


if __name__ == "__main__":
    main()
