"""``marl-vlcm protocol-variants``: paired comparisons of variants of the critic protocol run on the same data
and test clips (``marl-vlcm critic-protocol tag=...``): another backbone, another pretraining budget.

Every run of a plan is evaluated on the same test clips, so two variants pair clip by clip and seed by
seed. For each split and world, the difference ``variant - reference`` of every metric of the seed-mean
predictions gets a 95% CI from one episode bootstrap shared by both variants and all their seeds (a
resample draws the same episodes for everyone): what the variant changes, with the noise of the test set
and of the seeds it was trained with.

Verdict per (split, world, metric): ``better`` / ``worse`` when the CI excludes 0 (for ``mse``, ``mae``,
lower is better; ``|bias|`` and ``|picp - 0.9|`` are compared the same way), else ``inside`` the noise.

Run (after both variants' runs are finished):
``marl-vlcm protocol-variants variant=tiny4tok reference=tiny``
(``recipe=mc hint=off seeds=[0,1,2] clips_kind=causal`` by default; writes
``benchmarks/results/protocol_<variant>_vs_<reference>.{json,md}``). Two recipes of one plan pair the same
way: ``variant=T reference=T variant_recipe=td reference_recipe=mc`` (TD against MC at a budget).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING

from marl_vlcm.experiments.critic_protocol import METRICS, read_predictions
from marl_vlcm.experiments.grid import CHECKOUT
from marl_vlcm.experiments.results import RESULTS, check_choice, check_choices, command_line, machine, write_texts
from marl_vlcm.io import text_exists

# metrics where the variant is better when the difference is below zero; |bias| and coverage error are
# compared as distances from their ideal (0, and the intervals' nominal 0.9)
LOWER_IS_BETTER = {"mse", "mae", "abs_bias", "coverage_error", "mpiw"}
NOMINAL_COVERAGE = 0.9


@dataclass
class ProtocolVariantsConfig:
    """The two variants ``marl-vlcm protocol-variants`` pairs.

    Attributes:
        variant: the ``tag`` of the variant's critic-protocol runs.
        reference: the ``tag`` of the reference's runs.
        root: the critic protocol's data and runs (``marl-vlcm critic-protocol root=``).
        clips_kind: the runs' clips (``forward``: ``<root>/runs``; ``causal``: ``<root>/runs-causal``).
        recipe: the recipe of both variants' runs.
        variant_recipe: the variant's recipe instead (TD against MC: ``variant=T reference=T variant_recipe=td
            reference_recipe=mc``); ``None``: ``recipe``.
        reference_recipe: the reference's recipe instead; ``None``: ``recipe``.
        hint: the Offroad planner-hint setting of both (``on``, ``off``).
        seeds: the seeds of both.
        bootstrap_resamples: bootstrap resamples.
        metrics: the figures of the Markdown table (the JSON has all).
        out: results prefix (``None``: ``benchmarks/results/protocol_<variant>_vs_<reference>`` of the checkout).
    """

    variant: str = MISSING
    reference: str = MISSING
    root: str = str(CHECKOUT / "runs" / "critic_protocol")
    clips_kind: str = "causal"
    recipe: str = "mc"
    variant_recipe: str | None = None
    reference_recipe: str | None = None
    hint: str = "off"
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    bootstrap_resamples: int = 2000
    metrics: list[str] = field(default_factory=lambda: ["spearman", "mse", "abs_bias", "coverage_error"])
    out: str | None = None


def validate(cfg: ProtocolVariantsConfig) -> None:
    """Refuse a setting out of its choices before anything is read."""
    check_choice("clips_kind", cfg.clips_kind, ("forward", "causal"))
    check_choice("hint", cfg.hint, ("on", "off"))
    check_choices("metrics", cfg.metrics, [*METRICS, "abs_bias", "coverage_error"])


def run_name(tag: str, recipe: str, hint: str, seed: int) -> str:
    return f"{tag}-{recipe}-hint-{hint}-seed{seed}"


def variant_predictions(runs: Path, tag: str, recipe: str, hint: str, seeds: list[int]
                        ) -> list[dict[tuple[str, str], dict[str, np.ndarray]]]:
    """Each seed's test predictions of a variant (a ``SystemExit`` names a run whose evaluation is missing)."""
    out = []
    for seed in seeds:
        path = runs / run_name(tag, recipe, hint, seed) / "evaluation" / "predictions.csv"
        if not text_exists(path):  # the file, or a kept run's compressed one
            raise SystemExit(f"{path} does not exist: run marl-vlcm critic-protocol tag={tag} first")
        out.append(read_predictions(str(path)))
    return out


def figures(per_seed: list[dict[str, np.ndarray]], rows: np.ndarray) -> dict[str, float]:
    """The seed mean of every metric on clip ``rows``, with ``abs_bias`` and ``coverage_error`` added."""
    from marl_vlcm.jobs.evaluate_critic import value_metrics

    values = [value_metrics(p["pred"][rows], p["truth"][rows], p["lower"][rows], p["upper"][rows]) for p in per_seed]
    mean = {k: float(np.mean([v[k] for v in values])) for k in METRICS}
    mean["abs_bias"] = float(np.mean([abs(v["bias"]) for v in values]))
    mean["coverage_error"] = float(np.mean([abs(v["picp"] - NOMINAL_COVERAGE) for v in values]))
    return mean


def paired_differences(variant: list[dict], reference: list[dict], resamples: int, seed: int = 0) -> dict[str, Any]:
    """Per ``split/world``: both variants' seed-mean figures and their difference with a 95% CI from one
    episode bootstrap over the shared test clips, and the verdict per metric (module docstring)."""
    from marl_vlcm.metrics import cluster_bootstrap

    out: dict[str, Any] = {}
    for key in variant[0]:
        a, b = [p[key] for p in variant], [p[key] for p in reference]
        truth, episodes = b[0]["truth"], b[0]["episode"]
        for p in a + b:
            if not (np.allclose(p["truth"], truth) and np.array_equal(p["episode"], episodes)):
                raise ValueError(f"{key}: the variants were evaluated on different clips: they do not pair")

        def difference(rows: np.ndarray, a=a, b=b) -> dict[str, float]:
            fa, fb = figures(a, rows), figures(b, rows)
            return {k: fa[k] - fb[k] for k in fa}

        everything = np.arange(len(truth))
        point, ci = difference(everything), cluster_bootstrap(difference, episodes, resamples=resamples, seed=seed)
        verdicts = {}
        for metric, (low, high) in ci.items():
            if not (np.isfinite(low) and np.isfinite(high)) or low <= 0 <= high:
                verdicts[metric] = "inside"
            else:
                above = low > 0
                verdicts[metric] = "worse" if above == (metric in LOWER_IS_BETTER) else "better"
        out["/".join(key)] = {"variant": figures(a, everything), "reference": figures(b, everything),
                              "difference": point, "ci": {k: list(v) for k, v in ci.items()}, "verdict": verdicts,
                              "clips": int(len(truth)), "episodes": int(len(np.unique(episodes)))}
    return out


def markdown(results: dict[str, Any], meta: dict[str, Any], metrics: list[str]) -> str:
    from marl_vlcm.metrics import format_with_ci

    lines = [f"# {meta['variant']} against {meta['reference']} (paired, episode bootstrap)", "",
             f"`{meta['command']}`; {meta['recipe']} recipe, hint {meta['hint']}, seeds {meta['seeds']}.", "",
             "| split/world | " + " | ".join(f"{m}: {meta['variant']} / {meta['reference']} / difference [95% CI]"
                                            for m in metrics) + " |",
             "|---|" + "---|" * len(metrics)]
    for key, entry in results.items():
        cells = [f"{entry['variant'][m]:.3f} / {entry['reference'][m]:.3f} / "
                 f"{format_with_ci(entry['difference'][m], entry['ci'][m], '+.3f')} ({entry['verdict'][m]})"
                 for m in metrics]
        lines.append(f"| {key} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def run(cfg: ProtocolVariantsConfig) -> dict[str, Any]:
    """Pair the two variants' predictions and write the differences; the payload of the JSON."""
    validate(cfg)
    args = cfg
    runs = Path(args.root) / ("runs-causal" if args.clips_kind == "causal" else "runs")
    recipes = {"variant": args.variant_recipe or args.recipe, "reference": args.reference_recipe or args.recipe}
    # a variant's label: its tag, with its recipe where the two recipes differ
    labels = {side: getattr(args, side) + (f"-{recipes[side]}" if len(set(recipes.values())) > 1 else "")
              for side in recipes}
    variant = variant_predictions(runs, args.variant, recipes["variant"], args.hint, args.seeds)
    reference = variant_predictions(runs, args.reference, recipes["reference"], args.hint, args.seeds)
    results = paired_differences(variant, reference, args.bootstrap_resamples)
    meta = {"machine": machine(), "command": command_line("protocol-variants", cfg),
            "variant": labels["variant"], "reference": labels["reference"],
            "recipe": " vs ".join(dict.fromkeys(recipes.values())), "hint": args.hint,
            "seeds": args.seeds, "bootstrap_resamples": args.bootstrap_resamples}
    for side in recipes:
        summaries = [json.loads((runs / run_name(getattr(args, side), recipes[side], args.hint, s) / "summary.json")
                                .read_text()) for s in args.seeds]
        meta[f"{labels[side]}_steps"] = [s["steps"] for s in summaries]
        meta[f"{labels[side]}_train_wall_s"] = [s.get("train_wall_s") for s in summaries]
    out = Path(args.out) if args.out else RESULTS / f"protocol_{labels['variant']}_vs_{labels['reference']}"
    payload = {**meta, "results": results}
    write_texts(out, ((".json", json.dumps(payload, indent=1)), (".md", markdown(results, meta, args.metrics))))
    print(markdown(results, meta, args.metrics))
    return payload


def register_configs() -> None:
    """Store :class:`ProtocolVariantsConfig` as Hydra's ``protocol-variants`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="protocol-variants", node=ProtocolVariantsConfig)
