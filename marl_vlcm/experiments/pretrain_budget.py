"""``marl-vlcm pretrain-budget``: the MA-VLCM's quality against pretraining steps (the budget curve) and the
budget it is trained at.

For each budget ``B`` of ``budgets``, the critic protocol's plan (``recipe``, ``hint``, ``seeds``;
``marl-vlcm critic-protocol``) pretrains one run per seed of ``B`` optimizer steps, its schedule (warm-up,
cosine decay) set to that length, under the tag ``<tag>-s<B>`` (``reuse=[B:TAG]``: a finished plan of that
many steps under another tag), on the protocol's data, and evaluates it on the ``id-test`` and ``ood-test``
clips. Then, per budget and world: Spearman, MSE, bias and PICP of the seed mean with episode-bootstrap CIs
(the protocol's), the core-hours of a run, and a plot of Spearman against steps and core-hours. A step's
work does not depend on the budget (the same model, batch and data), and sharing the cores only slows it,
so a run's core-hours are its steps times the step cost: the smallest, over the budgets, of the seed mean
of each run's median step's wall-clock with one torch thread (the least-shared measurement; each budget's
own is listed too, since runs beside others measure their sharing). The data-loader worker adds 10-20% of
a core. The MLP control's runs (seconds long) are timed whole, start-up included, and keep their own.

The chosen budget: the smallest budget that no larger budget beats on the OOD mean Spearman (the mean over
the OOD worlds of the seed-mean Spearman), a larger one beating it when their paired difference has a 95%
CI above zero (a bootstrap of each world's test episodes, one draw shared by both budgets and all their
seeds: the same clips). One figure over the OOD worlds rather than one test per world: per world, one
world's rise and another's fall (the MLP control's noisy RWARE curve) would each count, and four tests at
95% flag a rise by chance far more often than one. When the largest budget is chosen (it beats every
smaller one), the report says the curve had not levelled off. Per world, the paired Spearman difference of
each step to the next budget is listed too, with the budget the per-world rule would choose (the smallest
whose next budget raises no OOD world with a CI above zero).

``critic=mlp`` draws the same curve for the observation-MLP control (``marl-vlcm pretrain-mlp`` on the same
training episodes and target, budgets 750 to 12,000 steps of 256 states; it has no interval, so no PICP).

Run: ``OMP_NUM_THREADS=1 marl-vlcm pretrain-budget tag=tiny4tok reuse=[300:tiny4tok]
"extra=['model.backbone=tiny-4tok']" [parallel=2]``; the MLP's: ``... critic=mlp tag=mlp`` (resumable: a rerun
skips finished runs, and a killed run resumes from its trainer state); ``report=true`` writes the figures of the
budgets whose runs are all finished (``benchmarks/results/pretrain_budget_<tag>.{json,md,png}``).
"""

from __future__ import annotations

import dataclasses
import json
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from omegaconf import MISSING

from marl_vlcm.experiments import critic_protocol, protocol_variants
from marl_vlcm.experiments.grid import CHECKOUT
from marl_vlcm.experiments.results import RESULTS, check_choice, command_line, machine, write_texts

SHOWN = ("spearman", "mse", "bias", "picp")
# doublings from 300 steps of 32 clips (the MA-VLCM) and from 750 steps of 256 states (the MLP control)
BUDGETS = {"vlcm": [300, 600, 1200, 2400, 4800], "mlp": [750, 1500, 3000, 6000, 12000]}




@dataclass
class PretrainBudgetConfig:
    """The budget curve of ``marl-vlcm pretrain-budget``.

    Attributes:
        tag: the variant (its runs are ``<tag>-s<steps>-...``).
        root: the critic protocol's data and runs (``marl-vlcm critic-protocol root=``).
        critic: ``vlcm``: the MA-VLCM; ``mlp``: the observation-MLP control (``marl-vlcm pretrain-mlp``).
        budgets: optimizer steps of each point of the curve (``None``: :data:`BUDGETS` of the critic).
        reuse: ``BUDGET:TAG`` items: a finished plan of that budget under another tag (``reuse=[300:tiny4tok]``).
        pretrain_overrides: more pretrain settings (every run; ``key=value``).
        recipe: the protocol's recipe of every run (``td``, ``mc``).
        hint: the Offroad planner-hint setting of every run (``on``, ``off``).
        seeds: the pretraining seeds of every budget.
        clips_kind: the protocol's clips (``forward``, ``causal``).
        parallel: runs at a time.
        bootstrap_resamples: bootstrap resamples of the budget rule.
        report: run nothing: the figures of the finished budgets.
        tiny: the protocol's minutes-long smoke scale (not for results).
        out: results prefix (``None``: ``benchmarks/results/pretrain_budget_<tag>`` of the checkout).
    """

    tag: str = MISSING
    root: str = str(CHECKOUT / "runs" / "critic_protocol")
    critic: str = "vlcm"
    budgets: list[int] | None = None
    reuse: list[str] = field(default_factory=list)
    pretrain_overrides: list[str] = field(default_factory=list)
    recipe: str = "mc"
    hint: str = "off"
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    clips_kind: str = "causal"
    parallel: int = 1
    bootstrap_resamples: int = 2000
    report: bool = False
    tiny: bool = False
    out: str | None = None


def reused_tags(reuse: list[str]) -> dict[str, str]:
    """``{budget: tag}`` of the ``BUDGET:TAG`` items (``BUDGET=TAG`` is read too)."""
    return dict(item.replace("=", ":", 1).split(":", 1) for item in reuse)


def validate(cfg: PretrainBudgetConfig) -> None:
    """Refuse a setting out of its choices, or a ``reuse`` item that is not ``BUDGET:TAG``."""
    check_choice("critic", cfg.critic, critic_protocol.CRITICS)
    check_choice("recipe", cfg.recipe, list(critic_protocol.RECIPES))
    check_choice("hint", cfg.hint, critic_protocol.HINTS)
    check_choice("clips_kind", cfg.clips_kind, list(critic_protocol.CLIPS))
    bad = [item for item in cfg.reuse if not re.fullmatch(r"\d+[:=][\w-]+", item)]
    if bad:
        raise ValueError(f"reuse={bad} is invalid; valid: BUDGET:TAG items, e.g. reuse=[300:tiny4tok]")


def budget_tags(args: PretrainBudgetConfig) -> dict[int, str]:
    reuse = reused_tags(args.reuse)
    return {b: reuse.get(str(b), f"{args.tag}-s{b}") for b in args.budgets}


def protocol_config(args: PretrainBudgetConfig, budget: int, tag: str,
                    report: bool) -> critic_protocol.CriticProtocolConfig:
    """The critic protocol's plan of one budget."""
    out = Path(args.root) / "budget" / f"critic_protocol_{tag}"
    return critic_protocol.CriticProtocolConfig(
        root=str(args.root), critic=args.critic, clips_kind=args.clips_kind, recipes=[args.recipe], hints=[args.hint],
        seeds=list(args.seeds), steps=budget, tag=tag, parallel=args.parallel, out=str(out),
        pretrain_overrides=list(args.pretrain_overrides), report=report, tiny=args.tiny)


def budget_results(args: PretrainBudgetConfig, budget: int, tag: str) -> dict[str, Any] | None:
    """The protocol's aggregated figures of a budget whose runs are all finished (else ``None``)."""
    try:
        payload = critic_protocol.run(protocol_config(args, budget, tag, report=True))
    except SystemExit:
        return None
    if payload["unfinished_runs"]:
        return None
    entry = payload["results"][f"hint-{args.hint}"][args.recipe]
    if sorted(entry["steps"]) != [budget] * len(args.seeds):
        raise SystemExit(f"tag {tag}: its runs have {entry['steps']} steps, not {budget}")
    return entry


def ood_spearman_replicates(per_seed: list[dict], resamples: int, seed: int = 0) -> dict[tuple[str, str], np.ndarray]:
    """Per OOD world, the seed-mean Spearman of a variant's per-seed predictions on all its test clips
    (entry 0) and on each of ``resamples`` bootstrap draws of the world's test episodes (entries 1...; the
    draws depend on the episodes and ``seed`` only, so variants on the same clips share them)."""
    from marl_vlcm.metrics import cluster_resamples, spearman

    worlds = sorted(k for k in per_seed[0] if k[0] == "ood")
    if not worlds:
        raise ValueError("no OOD world in the predictions: the budget rule needs the ood-test split")
    out = {}
    for i, world in enumerate(worlds):
        rows = [slice(None), *cluster_resamples(per_seed[0][world]["episode"], resamples, seed + i)]
        out[world] = np.array([np.mean([spearman(p[world]["pred"][r], p[world]["truth"][r]) for p in per_seed])
                               for r in rows])
    return out


def mean_ood_spearman_difference(a: dict[tuple[str, str], np.ndarray],
                                 b: dict[tuple[str, str], np.ndarray]) -> dict[str, Any]:
    """``a - b`` of the OOD mean Spearman (:func:`ood_spearman_replicates` of two variants on the same
    clips) with a 95% CI from the shared, world-stratified bootstrap draws."""
    if a.keys() != b.keys():
        raise ValueError(f"the variants' OOD worlds differ: {sorted(a)} against {sorted(b)}")
    differences = np.nanmean(np.stack([a[w] - b[w] for w in a]), 0)
    low, high = (float(q) for q in np.nanquantile(differences[1:], [0.025, 0.975]))
    return {"difference": float(differences[0]), "ci": [low, high], "beats": low > 0}


def choose_budget(args: PretrainBudgetConfig, finished: dict[int, str]) -> dict[str, Any]:
    """The chosen budget by the module docstring's rule: every larger budget against every smaller one on
    the OOD mean Spearman, and per OOD world the paired Spearman difference of each step to the next budget
    with the per-world rule's choice."""
    runs = Path(args.root) / critic_protocol.runs_dir_name(args.critic, args.clips_kind)
    budgets = sorted(finished)
    predictions = {b: protocol_variants.variant_predictions(runs, finished[b], args.recipe, args.hint, args.seeds)
                   for b in budgets}
    replicates = {b: ood_spearman_replicates(predictions[b], args.bootstrap_resamples) for b in budgets}
    pairs = [{"from": low, "to": high, **mean_ood_spearman_difference(replicates[high], replicates[low])}
             for i, low in enumerate(budgets) for high in budgets[i + 1:]]
    unbeaten = [b for b in budgets if not any(p["beats"] for p in pairs if p["from"] == b)]
    chosen = unbeaten[0] if len(budgets) > 1 else None
    steps_up = []
    for low, high in zip(budgets, budgets[1:]):
        ood_only = [[{k: v for k, v in seed.items() if k[0] == "ood"} for seed in predictions[x]] for x in (high, low)]
        diff = protocol_variants.paired_differences(*ood_only, args.bootstrap_resamples)
        ood = {k: {"difference": v["difference"]["spearman"], "ci": v["ci"]["spearman"],
                   "verdict": v["verdict"]["spearman"]} for k, v in diff.items() if k.startswith("ood/")}
        steps_up.append({"from": low, "to": high, "ood_spearman": ood,
                         "improves": any(v["verdict"] == "better" for v in ood.values())})
    per_world = next((s["from"] for s in steps_up if not s["improves"]), budgets[-1] if len(budgets) > 1 else None)
    return {"chosen": chosen, "levelled_off": chosen is not None and chosen != budgets[-1], "pairs": pairs,
            "steps_up": steps_up, "per_world_choice": per_world,
            "rule": "the smallest budget that no larger budget beats on the OOD mean Spearman (the mean over the OOD "
                    "worlds of the seed-mean Spearman; beats: a paired 95% CI, stratified episode bootstrap, above 0)",
            "per_world_rule": "the smallest budget whose next budget raises the Spearman of no OOD world with a "
                              "paired 95% episode-bootstrap CI above zero"}


def measured_step_seconds(entry: dict[str, Any]) -> float:
    """A budget's seed mean of its runs' median step (wall-clock seconds, one torch thread)."""
    return float(np.mean(entry["s_per_step"]))


def step_cost(curve: dict[int, dict[str, Any]], critic: str = "vlcm") -> float | None:
    """The seconds of one step: the least-shared budget's :func:`measured_step_seconds` (module docstring);
    ``None`` for the MLP, whose runs are timed whole (start-up included), so each keeps its own."""
    if critic != "vlcm":
        return None
    return min(measured_step_seconds(entry) for entry in curve.values())


def core_hours(entry: dict[str, Any], seconds_per_step: float | None) -> float:
    """A run's core-hours: its steps (the seed mean) x the step cost (``None``: its own measured seconds)."""
    if seconds_per_step is None:
        return float(np.mean([s * n for s, n in zip(entry["s_per_step"], entry["steps"])])) / 3600
    return float(np.mean(entry["steps"])) * seconds_per_step / 3600


def plot(curve: dict[int, dict[str, Any]], path: Path, critic: str) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from marl_vlcm.plots import save_figure

    budgets = sorted(curve)
    worlds = sorted({w for b in budgets for w in curve[b]["worlds"]})
    hours = [core_hours(curve[b], step_cost(curve, critic)) for b in budgets]
    fig, axes = plt.subplots(2, 2, figsize=(10, 7), sharey="row")
    for row, split in enumerate(("id", "ood")):
        for col, (xs, label) in enumerate(((budgets, "pretraining steps"), (hours, "core-hours per run"))):
            ax = axes[row, col]
            for world in (w for w in worlds if w.startswith(split + "/")):
                means = [curve[b]["worlds"][world]["mean"] for b in budgets]
                y = np.array([m["spearman"] for m in means])
                ci = np.array([m["ci"]["spearman"] for m in means])
                ax.errorbar(xs, y, yerr=[y - ci[:, 0], ci[:, 1] - y], marker="o", capsize=3, label=world)
            ax.set_xscale("log", base=2)
            ax.set_xlabel(label)
            ax.set_ylabel(f"{split} Spearman (seed mean, 95% CI)")
            ax.grid(alpha=0.3)
        axes[row, 0].legend(fontsize=7)
    return save_figure(fig, path)


def cost_line(curve: dict[int, dict[str, Any]], critic: str) -> str:
    """How the core-minutes of the table were obtained, with each budget's measured step."""
    measured = ", ".join(f"{b} steps {measured_step_seconds(curve[b]):.3f} s" for b in sorted(curve))
    cost = step_cost(curve, critic)
    if cost is None:
        return f"Core-minutes: each run's wall-clock with one thread, start-up included (per step: {measured})."
    return (f"Core-minutes: steps x the step cost {cost:.3f} s, the least-shared budget's median step (measured "
            f"per budget: {measured}).")


def markdown(curve: dict[int, dict[str, Any]], choice: dict[str, Any], meta: dict[str, Any]) -> str:
    from marl_vlcm.metrics import format_with_ci

    budgets = sorted(curve)
    shown = SHOWN if meta["critic"] == "vlcm" else tuple(k for k in SHOWN if k != "picp")  # the MLP has no interval
    lines = [f"# Pretraining budget curve: {meta['tag']} ({meta['critic']})", "", f"`{meta['command']}`", "",
             f"{meta['recipe']} recipe, hint {meta['hint']}, seeds {meta['seeds']}; one thread per run.", "",
             cost_line(curve, meta["critic"]), "",
             "| world | steps | core-min/run | " + " | ".join(shown) + " |", "|---|---|---|" + "---|" * len(shown)]
    for world in sorted({w for b in budgets for w in curve[b]["worlds"]}):
        for b in budgets:
            m = curve[b]["worlds"][world]["mean"]
            minutes = 60 * core_hours(curve[b], step_cost(curve, meta["critic"]))
            lines.append(f"| {world} | {b} | {minutes:.1f} | "
                         + " | ".join(format_with_ci(m[k], m["ci"].get(k), ".3f") for k in shown) + " |")
    lines += ["", f"Rule: {choice['rule']}.", "", "| larger - smaller budget | OOD mean Spearman difference [95% CI] "
              "| beats |", "|---|---|---|"]
    lines += [f"| {p['to']} - {p['from']} | {format_with_ci(p['difference'], p['ci'], '+.3f')} | "
              f"{'yes' if p['beats'] else 'no'} |" for p in choice["pairs"]]
    lines += ["", "Per OOD world, each step to the next budget (paired Spearman difference [95% CI]):", ""]
    for step in choice["steps_up"]:
        cells = ", ".join(f"{w} {format_with_ci(v['difference'], v['ci'], '+.3f')} ({v['verdict']})"
                          for w, v in step["ood_spearman"].items())
        lines.append(f"- {step['from']} -> {step['to']} steps: {cells}")
    if choice["chosen"] is None:
        lines += ["", "No budget chosen yet: the rule needs two finished budgets."]
    else:
        tail = "" if choice["levelled_off"] else " (it beats every smaller budget: still improving at the largest)"
        lines += ["", f"Chosen budget: {choice['chosen']} steps{tail}. The per-world rule ({choice['per_world_rule']}) "
                  f"would choose {choice['per_world_choice']}."]
    return "\n".join(lines) + "\n"


def run(cfg: PretrainBudgetConfig) -> dict[str, Any]:
    """Run (unless ``report=true``) every budget's plan, cheapest first, then write the curve, the chosen budget
    and the plot; the payload of the JSON."""
    validate(cfg)
    command = command_line("pretrain-budget", cfg)
    args = dataclasses.replace(cfg, budgets=list(cfg.budgets or BUDGETS[cfg.critic]))
    tags = budget_tags(args)
    if not args.report:
        for budget, tag in tags.items():  # the cheapest first: a sitting that ends early leaves whole budgets
            critic_protocol.run(protocol_config(args, budget, tag, report=False))
    curve = {b: r for b, t in tags.items() if (r := budget_results(args, b, t)) is not None}
    if not curve:
        raise SystemExit("no budget has all its runs finished yet")
    choice = choose_budget(args, {b: tags[b] for b in curve})
    meta = {"machine": machine(), "command": command,
            "critic": args.critic, "tag": args.tag, "tags": {str(b): t for b, t in tags.items()},
            "recipe": args.recipe, "hint": args.hint,
            "seeds": args.seeds, "finished_budgets": sorted(curve),
            "unfinished_budgets": [b for b in args.budgets if b not in curve]}
    out = Path(args.out) if args.out else RESULTS / f"pretrain_budget_{args.tag}"
    cost = step_cost(curve, args.critic)
    cost = {"step_cost_s": cost, "core_hours_per_run": {str(b): core_hours(curve[b], cost) for b in sorted(curve)}}
    payload = {**meta, **cost, "choice": choice, "curve": {str(b): curve[b] for b in sorted(curve)}}
    write_texts(out, ((".json", json.dumps(payload, indent=1)), (".md", markdown(curve, choice, meta))))
    plot(curve, out.with_suffix(".png"), args.critic)
    print(markdown(curve, choice, meta))
    return payload


def register_configs() -> None:
    """Store :class:`PretrainBudgetConfig` as Hydra's ``pretrain-budget`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="pretrain-budget", node=PretrainBudgetConfig)
