"""``marl-vlcm language-report``: the language ablations' table: does the MA-VLCM's value follow the prompt,
against critics that know the constraint without words and critics that do not know it?

Reads the runs of ``marl-vlcm language-ablations`` (``<root>/<critic>/seed<k>/evaluation/prompt_swap.csv``,
one row per test clip and prompt of its family: its true prompt, every other constraint of the family and the
empty prompt, with the exact counterfactual return). Every critic is scored on the same clips, so per split
(``id``, ``ood``, ``heldout``) and group (each constraint kind of the clips' true constraints, and all clips):

* the figures of :mod:`marl_vlcm.jobs.prompt_swap` (swapped Spearman and MSE against the counterfactual returns,
  sign agreement, empty-prompt shift) and the true prompt's Spearman, of each seed's critic alone, then their
  **mean over seeds** (what one pretraining run gives, not an ensemble of the seeds);
* 95% CIs from a bootstrap of the test episodes (``world/episode`` clusters), **one draw shared by every
  critic and seed**, so the differences ``vlcm - <ablation>`` pair clip by clip; a difference is ``better`` or
  ``worse`` when its CI excludes 0 (for the MSE lower is better; the empty-prompt shift, which has no better
direction, is ``higher`` or ``lower``), else ``inside`` the noise.

A critic whose value ignores the prompt (``mlp``: it reads no constraint) never moves its value when the prompt
is swapped: its sign agreement is 0 (a tie never has the return difference's sign) and its swapped Spearman is
the true-prompt one's share of the counterfactual spread. What the words add over knowing the constraint is
``vlcm - mlp-code``; over not knowing it, ``vlcm - constant`` and ``vlcm - mlp``.

Run (after the ablations): ``marl-vlcm language-report root=runs/language`` (writes
``benchmarks/results/language_ablations.{json,md,png}``).
"""

from __future__ import annotations

import csv
import io
import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_vlcm.experiments.grid import CHECKOUT
from marl_vlcm.experiments.results import RESULTS, check_choices, command_line, machine, write_texts
from marl_vlcm.io import read_text, text_exists

CRITICS = ("vlcm", "constant", "mlp-code", "mlp")
REFERENCE = "vlcm"
FIGURES = ("true_spearman", "swap_spearman", "swap_mse", "sign_agreement", "empty_shift", "within_sign_agreement",
           "within_spearman")
PARAPHRASE_FIGURES = ("swap_spearman", "paraphrase_swap_spearman", "paraphrase_gap")
LOWER_IS_BETTER = ("swap_mse",)
UNORDERED = ("empty_shift",)  # no direction is better: its difference is "higher" or "lower"
ALL = "all"


@dataclass
class LanguageReportConfig:
    """The runs ``marl-vlcm language-report`` reads and where its table goes.

    Attributes:
        root: the language ablations' runs (``<root>/<critic>/seed<k>/evaluation/prompt_swap.csv``).
        seeds: the seeds of every critic.
        critics: the critics (:data:`CRITICS` or ``language-ablations``' variants: folders under ``root``;
            :data:`REFERENCE` among them).
        held_out: the constraints held out of pretraining (``language-ablations``' ``keep_out_west``): the
            within-kind figures leave out the swaps to them from trained constraints.
        bootstrap_resamples: bootstrap resamples of the test episodes.
        seed: the bootstrap's seed.
        out: results prefix (``.json``, ``.md`` and ``.png`` are written).
    """

    root: str = str(CHECKOUT / "runs" / "language")
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    critics: list[str] = field(default_factory=lambda: list(CRITICS))
    held_out: list[str] = field(default_factory=lambda: ["keep_out_west"])
    bootstrap_resamples: int = 2000
    seed: int = 0
    out: str = str(RESULTS / "language_ablations")


def validate(cfg: LanguageReportConfig) -> None:
    """Refuse a critic that is neither of :data:`CRITICS` nor a folder under ``root``, and critics without the
    reference."""
    found = sorted(p.name for p in Path(cfg.root).glob("*") if p.is_dir()) if Path(cfg.root).is_dir() else []
    check_choices("critics", cfg.critics, tuple(dict.fromkeys([*CRITICS, *found])))
    if REFERENCE not in cfg.critics:
        raise SystemExit(f"critics={cfg.critics} lacks {REFERENCE}, the critic the others are compared with")


def read_rows(path: Path) -> dict[str, np.ndarray]:
    """A ``prompt_swap.csv`` (or its ``.gz``, as kept runs store it) as columns (``value`` and ``truth`` as
    floats, the emptied prompt as ``EMPTY``)."""
    from marl_vlcm.jobs.prompt_swap import CANONICAL, CSV_EMPTY, EMPTY

    records = list(csv.DictReader(io.StringIO(read_text(path), newline="")))  # or prompt_swap.csv.gz
    if not records:
        raise ValueError(f"{path} has no rows")
    columns = {k: np.array([r[k] for r in records]) for k in records[0]}
    for key in ("value", "truth"):
        columns[key] = columns[key].astype(float)
    columns["constraint"] = np.where(columns["constraint"] == CSV_EMPTY, EMPTY, columns["constraint"])
    if "phrasing" in columns:  # the paraphrase rows' figures are the evaluation's own (evaluation.json)
        columns = {k: v[columns["phrasing"].astype(int) == CANONICAL] for k, v in columns.items() if k != "phrasing"}
    return columns


def seed_rows(paths: list[Path]) -> list[dict[str, np.ndarray]]:
    """The rows of one critic, one table per seed (the same clips and prompts in the same order, checked)."""
    tables = [read_rows(p) for p in paths]
    first = tables[0]
    for path, table in zip(paths[1:], tables[1:]):
        for key in ("split", "world", "clip", "constraint"):
            if not np.array_equal(table[key], first[key]):
                raise ValueError(f"{path} holds other clips or prompts than {paths[0]} (column {key})")
    return tables


def group_rows(rows: dict[str, np.ndarray], split: str, kind_of: dict[str, str],
               held_out: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """The rows of ``split`` for each constraint kind of the clips' true constraints and for ``all``, each
    with a clip id unique across worlds and its ``world/episode`` cluster, in prompt-swap form. The
    within-kind figures leave out the swaps from a trained constraint to a ``held_out`` one (so on the ID and
    OOD splits they are among the trained variants; the held-out split's clips swap from it to the others)."""
    from marl_vlcm.jobs.prompt_swap import EMPTY, same_kind, with_true_columns

    in_split = rows["split"] == split
    world_clip = np.char.add(np.char.add(rows["world"], "/"), rows["clip"])
    _, clip_ids = np.unique(world_clip, return_inverse=True)
    # one-letter codes for the constraint names (the emptied prompt stays EMPTY): the bootstrap compares them
    # thousands of times, and short strings compare several times faster
    names = sorted((set(rows["constraint"]) | set(rows["true_constraint"])) - {EMPTY})
    code = {**{name: chr(ord("A") + i) for i, name in enumerate(names)}, EMPTY: EMPTY}
    base = {"clip": clip_ids, "episode": np.char.add(np.char.add(rows["world"], "/"), rows["episode"]),
            "constraint": np.array([code[c] for c in rows["constraint"]]),
            "true_constraint": np.array([code[c] for c in rows["true_constraint"]]),
            "value": rows["value"], "truth": rows["truth"],
            "same_kind": same_kind(rows["constraint"], rows["true_constraint"], kind_of)
            & ~(np.isin(rows["constraint"], held_out) & ~np.isin(rows["true_constraint"], held_out))}
    kinds = np.array([kind_of.get(c, c) for c in rows["true_constraint"]])
    out = {}
    for group in (*sorted(set(kinds[in_split])), ALL):
        pick = in_split & ((kinds == group) if group != ALL else True)
        if pick.any():
            out[group] = with_true_columns({k: v[pick] for k, v in base.items()})
    return out


def figures(seeds: list[dict[str, np.ndarray]], index: np.ndarray | slice) -> dict[str, float]:
    """The prompt-swap figures and the true prompt's Spearman on rows ``index``, of each seed's table, averaged
    over the seeds."""
    from marl_vlcm.jobs.prompt_swap import swap_figures
    from marl_vlcm.metrics import spearman

    per_seed = []
    for rows in seeds:
        picked = {k: v[index] for k, v in rows.items() if k != "episode"}  # the clusters are not a figure's input
        true = picked["constraint"] == picked["true_constraint"]
        per_seed.append({**swap_figures(picked),
                         "true_spearman": float(spearman(picked["value"][true], picked["truth"][true]))})
    return {f: float(np.mean([s[f] for s in per_seed])) for f in FIGURES}


def group_report(per_critic: dict[str, list[dict[str, np.ndarray]]], resamples: int, seed: int) -> dict[str, Any]:
    """Each critic's seed-mean figures with CIs and each ablation's paired difference from :data:`REFERENCE`,
    on one episode bootstrap shared by all critics and seeds (``per_critic``: one row table per seed)."""
    from marl_vlcm.metrics import cluster_resamples

    reference = per_critic[REFERENCE][0]
    for name, seeds in per_critic.items():
        for rows in seeds:
            if not (np.array_equal(rows["clip"], reference["clip"])
                    and np.array_equal(rows["constraint"], reference["constraint"])):
                raise ValueError(f"critic {name} was scored on other clips or prompts than {REFERENCE}")
    draws = cluster_resamples(reference["episode"], resamples, seed)
    replicates = {name: [figures(rows, slice(None))] + [figures(rows, d) for d in draws]
                  for name, rows in per_critic.items()}

    def summary(values: np.ndarray) -> dict[str, Any]:
        finite = values[1:][np.isfinite(values[1:])]
        ci = [float(q) for q in np.quantile(finite, [0.025, 0.975])] if len(finite) else [np.nan, np.nan]
        return {"value": float(values[0]), "ci": ci}

    out: dict[str, Any] = {"clips": int(len(np.unique(reference["clip"]))),
                           "episodes": int(len(np.unique(reference["episode"]))), "critics": {}, "differences": {}}
    for name, reps in replicates.items():
        out["critics"][name] = {f: summary(np.array([r[f] for r in reps])) for f in FIGURES}
        out["critics"][name]["per_seed"] = [figures([rows], slice(None)) for rows in per_critic[name]]
    for name in per_critic:
        if name == REFERENCE:
            continue
        entry = {}
        for f in FIGURES:
            diff = summary(np.array([a[f] - b[f] for a, b in zip(replicates[REFERENCE], replicates[name])]))
            low, high = diff["ci"]
            if not (low > 0 or high < 0):
                verdict = "inside"
            elif f in UNORDERED:
                verdict = "higher" if low > 0 else "lower"
            else:
                verdict = "better" if (high < 0 if f in LOWER_IS_BETTER else low > 0) else "worse"
            entry[f] = {**diff, "verdict": verdict}
        out["differences"][f"{REFERENCE}-{name}"] = entry
    return out


def markdown(payload: dict[str, Any]) -> str:
    from marl_vlcm.metrics import format_with_ci

    names = {"true_spearman": "true-prompt Spearman", "swap_spearman": "swapped Spearman", "swap_mse": "swapped MSE",
             "sign_agreement": "sign agreement", "empty_shift": "empty-prompt shift",
             "within_sign_agreement": "within-kind sign agreement", "within_spearman": "within-kind Spearman"}
    lines = ["# Language ablations: the prompt swap", "", f"`{payload['command']}`", "",
             f"Seeds {payload['seeds']} per critic: each seed's critic scored alone, the figures averaged over seeds; "
             "95% CIs from one bootstrap of the test episodes shared by every critic and seed.", ""]
    for split, groups in payload["splits"].items():
        lines += [f"## {split}", "", "| group | critic | " + " | ".join(names[f] for f in FIGURES) + " |",
                  "|---|---|" + "---|" * len(FIGURES)]
        for group, entry in groups.items():
            for critic, figs in entry["critics"].items():
                spec = lambda f: "+.3f" if f == "empty_shift" else ".3f"  # noqa: E731
                lines.append(f"| {group} | {critic} | " + " | ".join(
                    format_with_ci(figs[f]["value"], figs[f]["ci"], spec(f)) for f in FIGURES) + " |")
        lines += ["", "| group | difference | " + " | ".join(names[f] for f in FIGURES) + " |",
                  "|---|---|" + "---|" * len(FIGURES)]
        for group, entry in groups.items():
            for pair, figs in entry["differences"].items():
                lines.append(f"| {group} | {pair} | " + " | ".join(
                    f"{format_with_ci(figs[f]['value'], figs[f]['ci'], '+.3f')} ({figs[f]['verdict']})"
                    for f in FIGURES) + " |")
        lines.append("")
    if payload.get("paraphrases"):
        lines += ["## Paraphrases", "", "Each critic's evaluation under the paraphrase set (`evaluate-critic "
                  "prompt_file=`): the swapped Spearman with every constraint in its canonical clause and in its "
                  "paraphrases, and the difference; mean over seeds, then each seed's value [its evaluation's "
                  "episode-bootstrap CI].", "",
                  "| split | critic | canonical swapped Spearman | paraphrased swapped Spearman | difference | "
                  "per seed (difference) |", "|---|---|---|---|---|---|"]
        for split, critics in payload["paraphrases"].items():
            for critic, entry in critics.items():
                seeds = "; ".join(format_with_ci(s["paraphrase_gap"], s["ci"]["paraphrase_gap"], "+.3f")
                                  for s in entry["per_seed"])
                lines.append(f"| {split} | {critic} | {entry['swap_spearman']:.3f} | "
                             f"{entry['paraphrase_swap_spearman']:.3f} | {entry['paraphrase_gap']:+.3f} | {seeds} |")
        lines.append("")
    return "\n".join(lines)


def paraphrase_summary(root: Path, critics: list[str], seeds: list[int]) -> dict[str, Any]:
    """Per split and critic, the paraphrase figures of its evaluations (``evaluation.json``'s ``paraphrases``)
    averaged over seeds, with each seed's; critics evaluated without a paraphrase set are left out."""
    out: dict[str, Any] = {}
    for critic in critics:
        paths = [root / critic / f"seed{s}" / "evaluation" / "evaluation.json" for s in seeds]
        if not all(p.is_file() for p in paths):
            continue
        runs = [json.loads(read_text(p)) for p in paths]
        for split in runs[0]["splits"]:
            entries = [r["splits"].get(split, {}).get("paraphrases") for r in runs]
            if not all(entries):
                continue
            out.setdefault(split, {})[critic] = {
                **{f: float(np.mean([e[f] for e in entries])) for f in PARAPHRASE_FIGURES},
                "per_seed": [{**{f: e[f] for f in PARAPHRASE_FIGURES}, "ci": e["ci"]} for e in entries]}
    return out


def plot(payload: dict[str, Any], path: Path) -> Path:
    """Bars of each critic's figures over all clips of each split, with their 95% CIs: sign agreement, swapped
    and true-prompt Spearman."""
    from marl_vlcm.plots import plt, save_figure

    shown = ("sign_agreement", "swap_spearman", "true_spearman")
    splits = list(payload["splits"])
    critics = payload["critics"]
    width = 0.8 / len(critics)
    fig, axes = plt.subplots(1, len(shown), figsize=(4.6 * len(shown), 3.6), squeeze=False)
    for ax, figure in zip(axes[0], shown):
        for k, critic in enumerate(critics):
            cells = [payload["splits"][s][ALL]["critics"][critic][figure] for s in splits]
            values = np.array([c["value"] for c in cells])
            errors = np.abs(np.array([c["ci"] for c in cells]).T - values)
            ax.bar(np.arange(len(splits)) + (k - (len(critics) - 1) / 2) * width, values, width, yerr=errors,
                   capsize=2, label=critic)
        ax.set_xticks(np.arange(len(splits)), splits)
        ax.set_title(figure.replace("_", " "))
        ax.grid(alpha=0.3, axis="y")
    axes[0][0].legend(fontsize=7)
    fig.suptitle(f"Prompt swap, all clips per split (seeds {payload['seeds']}, 95% episode CIs)")
    return save_figure(fig, path)


def run(cfg: LanguageReportConfig) -> dict[str, Any]:
    """Score every critic and seed on the prompt-swap rows and write the table; the payload of the JSON."""
    from marl_vlcm.jobs.evaluate_critic import constraint_kinds

    validate(cfg)
    args = cfg
    root = Path(args.root)
    paths = {c: [root / c / f"seed{s}" / "evaluation" / "prompt_swap.csv" for s in args.seeds]
             for c in args.critics}
    missing = [str(p) for ps in paths.values() for p in ps if not text_exists(p)]
    if missing:
        raise SystemExit(f"{len(missing)} evaluations are not there yet (run marl-vlcm language-ablations): "
                         + ", ".join(missing[:4]) + (" ..." if len(missing) > 4 else ""))
    rows = {c: seed_rows(ps) for c, ps in paths.items()}
    kinds = constraint_kinds()
    splits: dict[str, Any] = {}
    for split in dict.fromkeys(rows[REFERENCE][0]["split"].tolist()):
        grouped = {c: [group_rows(r, split, kinds, tuple(args.held_out)) for r in seeds] for c, seeds in rows.items()}
        splits[split] = {g: group_report({c: [s[g] for s in grouped[c]] for c in args.critics},
                                         args.bootstrap_resamples, args.seed)
                         for g in grouped[REFERENCE][0]}
    payload = {"machine": machine(), "command": command_line("language-report", cfg),
               "root": str(args.root), "seeds": args.seeds, "critics": args.critics, "splits": splits,
               "paraphrases": paraphrase_summary(root, list(args.critics), list(args.seeds))}
    out = Path(args.out)
    write_texts(out, ((".json", json.dumps(payload, indent=1)), (".md", markdown(payload))))
    plot(payload, out.with_suffix(".png"))
    print(markdown(payload))
    return payload


def register_configs() -> None:
    """Store :class:`LanguageReportConfig` as Hydra's ``language-report`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="language-report", node=LanguageReportConfig)
