"""Prompt-swap figures of a value critic: does the prompt move the values the way the returns move?

Every test clip of a world with task constraints is valued under its true prompt, under every other prompt
of its family (the same world stating another constraint) and under an empty prompt. Its counterfactual
return under each constraint is exact (:mod:`marl_vlcm.data.counterfactual`). Per group of clips (a world,
or every world of one constraint kind), with episode-bootstrap intervals:

* ``swap_spearman`` / ``swap_mse``: Spearman rho and MSE of the swapped values (other prompts of the family)
  against the counterfactual returns;
* ``sign_agreement``: of the (true prompt, swapped prompt) pairs of one clip whose returns differ, the
  share whose value difference has the sign of the return difference;
* ``empty_shift``: the mean change of a clip's value when its prompt is emptied.
"""

from __future__ import annotations

from typing import Any

import numpy as np

EMPTY = ""  # the label (and the text) of the emptied prompt
CSV_EMPTY = "empty"  # its label in ``prompt_swap.csv``
METRICS = ("swap_spearman", "swap_mse", "sign_agreement", "empty_shift")
RETURN_TIE = 1e-6  # returns closer than this count as equal (the constraint did not bite on that clip)
ROW_FIELDS = ("clip", "episode", "constraint", "true_constraint", "value", "truth")


def with_true_columns(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``rows`` plus ``true_value`` / ``true_truth``: the value and return of each row's clip under its true
    prompt (a bootstrap draw keeps whole episodes, so a row's clip always comes with its true row)."""
    is_true = rows["constraint"] == rows["true_constraint"]
    clips, first = np.unique(rows["clip"][is_true], return_index=True)
    missing = np.setdiff1d(rows["clip"], clips)
    if len(missing):
        raise ValueError(f"clips {missing[:5].tolist()} have no row under their true prompt")
    at = np.flatnonzero(is_true)[first][np.searchsorted(clips, rows["clip"])]
    return {**rows, "true_value": rows["value"][at], "true_truth": rows["truth"][at]}


def swap_figures(rows: dict[str, np.ndarray], index: np.ndarray | None = None) -> dict[str, float]:
    """The four figures on the rows ``index`` (all rows: ``None``) of a table with one row per (clip,
    prompt) (see :func:`with_true_columns`): ``clip`` ids, the prompt's ``constraint`` (``EMPTY``: emptied),
    the clip's ``true_constraint``, the critic's ``value`` and the counterfactual ``truth`` (unused on
    emptied rows), and the clip's ``true_value`` / ``true_truth``."""
    from scipy.stats import spearmanr

    pick = slice(None) if index is None else index
    constraint, true = rows["constraint"][pick], rows["true_constraint"][pick]
    value, truth = rows["value"][pick], rows["truth"][pick]
    true_value, true_truth = rows["true_value"][pick], rows["true_truth"][pick]
    swapped = (constraint != true) & (constraint != EMPTY)
    empty = constraint == EMPTY
    v, y = value[swapped], truth[swapped]
    rho = float(spearmanr(v, y).statistic) if len(v) > 1 and np.ptp(y) > 0 and np.ptp(v) > 0 else float("nan")
    d_value, d_return = v - true_value[swapped], y - true_truth[swapped]
    differs = np.abs(d_return) > RETURN_TIE
    agree = float(np.mean(np.sign(d_value[differs]) == np.sign(d_return[differs]))) if differs.any() else float("nan")
    return {"swap_spearman": rho, "swap_mse": float(np.mean((v - y) ** 2)) if len(v) else float("nan"),
            "sign_agreement": agree,
            "empty_shift": float(np.mean(value[empty] - true_value[empty])) if empty.any() else float("nan")}


def swap_metrics(rows: dict[str, np.ndarray], clusters: np.ndarray, *, resamples: int, confidence: float,
                 seed: int) -> dict[str, Any]:
    """:func:`swap_figures` with ``ci`` (episode-bootstrap intervals over ``clusters``, one label per row)
    and the counts they rest on."""
    from marl_vlcm.metrics import cluster_bootstrap

    rows = with_true_columns(rows)
    point = swap_figures(rows)
    ci = cluster_bootstrap(lambda i: swap_figures(rows, i), clusters, resamples=resamples, confidence=confidence,
                           seed=seed)
    is_true = rows["constraint"] == rows["true_constraint"]
    swapped = ~is_true & (rows["constraint"] != EMPTY)
    return {**point, "ci": {k: list(v) for k, v in ci.items()}, "clips": int(is_true.sum()),
            "swapped": int(swapped.sum()), "episodes": int(len(np.unique(clusters)))}


def concat_rows(tables: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """One table of the rows of several (clip ids are made distinct per table)."""
    out: dict[str, list] = {k: [] for k in ROW_FIELDS}
    offset = 0
    for table in tables:
        for key in ROW_FIELDS:
            out[key].append(table[key] + offset if key == "clip" else table[key])
        offset += int(table["clip"].max()) + 1 if len(table["clip"]) else 0
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def prompt_swap_results(worlds: dict[str, dict[str, np.ndarray]], kind_of: dict[str, str], *, resamples: int,
                        confidence: float, seed: int) -> dict[str, Any]:
    """Figures per world and per constraint kind (of the worlds' true constraints, e.g. every keep-out
    world together), clustered by episode (``world/episode`` across worlds)."""
    per_world = {name: swap_metrics(rows, rows["episode"], resamples=resamples, confidence=confidence, seed=seed)
                 for name, rows in worlds.items()}
    kinds: dict[str, list[str]] = {}
    for name, rows in worlds.items():
        kinds.setdefault(kind_of[str(rows["true_constraint"][0])], []).append(name)
    per_kind = {}
    for kind, names in kinds.items():
        rows = concat_rows([worlds[n] for n in names])
        clusters = np.concatenate([[f"{n}/{e}" for e in worlds[n]["episode"]] for n in names])
        per_kind[kind] = {**swap_metrics(rows, clusters, resamples=resamples, confidence=confidence, seed=seed),
                          "worlds": names}
    return {"worlds": per_world, "kinds": per_kind}


def prompt_swap_table(results: dict[str, Any]) -> str:
    """Markdown table of the prompt-swap figures of every split, per constraint kind then per world."""
    from marl_vlcm.metrics import format_with_ci

    level = int(round(100 * results.get("bootstrap", {}).get("confidence", 0.95)))
    lines = [f"Prompt swap: values under every other prompt of a clip's family and under an empty prompt "
             f"[{level}% CI, bootstrap over episodes]", "",
             "| split | group | swapped Spearman | swapped MSE | sign agreement | empty-prompt shift | clips | "
             "swapped | episodes |", "|---|---|---|---|---|---|---|---|---|"]
    for split, entry in results["splits"].items():
        swap = entry.get("prompt_swap")
        if not swap:
            continue
        for group, label in (("kinds", "kind {}"), ("worlds", "{}")):
            for name, m in swap[group].items():
                cells = [format_with_ci(m[k], m["ci"].get(k), "+.3f" if k == "empty_shift" else ".3f")
                         for k in METRICS]
                lines.append(f"| {split.upper()} | {label.format(name)} | " + " | ".join(cells)
                             + f" | {m['clips']} | {m['swapped']} | {m['episodes']} |")
    return "\n".join(lines)
