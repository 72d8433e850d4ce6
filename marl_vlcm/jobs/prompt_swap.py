"""Prompt-swap figures of a value critic: does the prompt move the values the way the returns move?

Every test clip of a world with task constraints is valued under its true prompt, under every other prompt
of its family (the same world stating another constraint) and under an empty prompt. Its counterfactual
return under each constraint is exact (:mod:`marl_vlcm.data.counterfactual`). Per group of clips (a world,
or every world of one constraint kind), with episode-bootstrap intervals:

* ``swap_spearman`` / ``swap_mse``: Spearman rho and MSE of the swapped values (other prompts of the family)
  against the counterfactual returns;
* ``sign_agreement``: of the (true prompt, swapped prompt) pairs of one clip whose returns differ, the
  share whose value difference has the sign of the return difference;
* ``empty_shift``: the mean change of a clip's value when its prompt is emptied;
* ``within_sign_agreement`` / ``within_spearman``: the sign agreement, and the Spearman rho of the value changes
  against the return changes, over the swaps to another constraint of the clip's own kind only (e.g. among the
  four ``keep_out`` sides): whether the critic reads the words that tell one variant of a kind from another,
  beyond the kind itself.

With a paraphrase set (``evaluate-critic prompt_file=``: constraint -> phrasings of its clause), every clip is
also valued under each phrasing of each constraint of its family (the canonical clause replaced in its prompt),
and :func:`paraphrase_results` gives, per phrasing, the Spearman of its values against its constraint's
counterfactual returns and their agreement (Spearman) with the canonical phrasing's values, and over all
phrasings the swapped Spearman under paraphrases beside the canonical one's, with their paired difference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

EMPTY = ""  # the label (and the text) of the emptied prompt
CSV_EMPTY = "empty"  # its label in ``prompt_swap.csv``
METRICS = ("swap_spearman", "swap_mse", "sign_agreement", "empty_shift", "within_sign_agreement", "within_spearman")
RETURN_TIE = 1e-6  # returns closer than this count as equal (the constraint did not bite on that clip)
ROW_FIELDS = ("clip", "episode", "constraint", "true_constraint", "value", "truth", "phrasing")
CANONICAL = -1  # the ``phrasing`` of a row valued under the world's own clause (k >= 0: the k-th paraphrase)


def canonical_rows(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The rows valued under the worlds' own phrasing (all of a table without a ``phrasing`` column)."""
    if "phrasing" not in rows:
        return rows
    keep = np.asarray(rows["phrasing"]).astype(int) == CANONICAL
    return {k: v[keep] for k, v in rows.items()}


def same_kind(constraint: np.ndarray, true: np.ndarray, kind_of: dict[str, str]) -> np.ndarray:
    """Whether each row's prompt states a constraint of its clip's true constraint's kind (never the emptied one)."""
    kinds = np.array([kind_of.get(c, c) for c in constraint])
    true_kinds = np.array([kind_of.get(c, c) for c in true])
    return (kinds == true_kinds) & (constraint != EMPTY)


def with_true_columns(rows: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """``rows`` plus ``true_value`` / ``true_truth``: the value and return of each row's clip under its true
    prompt (a bootstrap draw keeps whole episodes, so a row's clip always comes with its true row)."""
    rows = canonical_rows(rows)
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
    within = rows["same_kind"][pick][swapped] if "same_kind" in rows else np.zeros(len(v), bool)
    return {"swap_spearman": rho, "swap_mse": float(np.mean((v - y) ** 2)) if len(v) else float("nan"),
            "sign_agreement": _agreement(d_value[differs], d_return[differs]),
            "empty_shift": float(np.mean(value[empty] - true_value[empty])) if empty.any() else float("nan"),
            "within_sign_agreement": _agreement(d_value[differs & within], d_return[differs & within]),
            "within_spearman": _spearman(d_value[within], d_return[within])}


def _agreement(d_value: np.ndarray, d_return: np.ndarray) -> float:
    return float(np.mean(np.sign(d_value) == np.sign(d_return))) if len(d_value) else float("nan")


def _spearman(x: np.ndarray, y: np.ndarray) -> float:
    from scipy.stats import spearmanr

    return float(spearmanr(x, y).statistic) if len(x) > 1 and np.ptp(x) > 0 and np.ptp(y) > 0 else float("nan")


def swap_metrics(rows: dict[str, np.ndarray], clusters: np.ndarray, *, resamples: int, confidence: float,
                 seed: int) -> dict[str, Any]:
    """:func:`swap_figures` with ``ci`` (episode-bootstrap intervals over ``clusters``, one label per row)
    and the counts they rest on."""
    from marl_vlcm.metrics import cluster_bootstrap

    clusters = clusters[np.asarray(rows["phrasing"]).astype(int) == CANONICAL] if "phrasing" in rows else clusters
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
    fields = [k for k in (*ROW_FIELDS, "same_kind") if all(k in t for t in tables)]
    out: dict[str, list] = {k: [] for k in fields}
    offset = 0
    for table in tables:
        for key in fields:
            out[key].append(table[key] + offset if key == "clip" else table[key])
        offset += int(table["clip"].max()) + 1 if len(table["clip"]) else 0
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in out.items()}


def prompt_swap_results(worlds: dict[str, dict[str, np.ndarray]], kind_of: dict[str, str], *, resamples: int,
                        confidence: float, seed: int) -> dict[str, Any]:
    """Figures per world and per constraint kind (of the worlds' true constraints, e.g. every keep-out
    world together), clustered by episode (``world/episode`` across worlds)."""
    worlds = {name: {**rows, "same_kind": same_kind(rows["constraint"], rows["true_constraint"], kind_of)}
              for name, rows in worlds.items()}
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


def paraphrase_figures(rows: dict[str, np.ndarray], index: np.ndarray | None = None) -> dict[str, float]:
    """On the rows ``index`` of a table holding canonical and paraphrase rows (``phrasing``): ``swap_spearman``
    (canonical), ``paraphrase_swap_spearman`` (the same swaps with every constraint stated by its
    paraphrases, pooled) and their difference ``paraphrase_gap``."""
    pick = slice(None) if index is None else index
    phrasing = np.asarray(rows["phrasing"][pick]).astype(int)
    constraint, true = rows["constraint"][pick], rows["true_constraint"][pick]
    value, truth = rows["value"][pick], rows["truth"][pick]
    swapped = (constraint != true) & (constraint != EMPTY)
    canonical = _spearman(value[swapped & (phrasing == CANONICAL)], truth[swapped & (phrasing == CANONICAL)])
    paraphrased = _spearman(value[swapped & (phrasing != CANONICAL)], truth[swapped & (phrasing != CANONICAL)])
    return {"swap_spearman": canonical, "paraphrase_swap_spearman": paraphrased,
            "paraphrase_gap": paraphrased - canonical}


def paraphrase_results(worlds: dict[str, dict[str, np.ndarray]], phrasings: dict[str, list[str]], *,
                       resamples: int, confidence: float, seed: int) -> dict[str, Any]:
    """The paraphrase figures of a split's worlds (rows with a ``phrasing`` column), clustered by episode: over
    all clips (:func:`paraphrase_figures` with episode-bootstrap CIs), and per phrasing its values' Spearman
    against its constraint's counterfactual returns (``spearman``, beside the canonical clause's,
    ``canonical_spearman``) and against the canonical clause's values on the same clips (``agreement``)."""
    from marl_vlcm.metrics import cluster_bootstrap

    rows = concat_rows(list(worlds.values()))
    clusters = np.concatenate([[f"{n}/{e}" for e in worlds[n]["episode"]] for n in worlds])
    phrasing = rows["phrasing"].astype(int)
    point = paraphrase_figures(rows)
    ci = cluster_bootstrap(lambda i: paraphrase_figures(rows, i), clusters, resamples=resamples,
                           confidence=confidence, seed=seed)
    per_phrasing = []
    for constraint, texts in phrasings.items():
        of = rows["constraint"] == constraint
        canonical = of & (phrasing == CANONICAL)
        for k, text in enumerate(texts):
            mine = of & (phrasing == k)
            if not mine.any():
                continue
            # the same clips in the same order under both phrasings (rows are written clip by clip)
            per_phrasing.append({"constraint": constraint, "phrasing": k, "text": text, "clips": int(mine.sum()),
                                 "spearman": _spearman(rows["value"][mine], rows["truth"][mine]),
                                 "canonical_spearman": _spearman(rows["value"][canonical], rows["truth"][canonical]),
                                 "agreement": _spearman(rows["value"][mine], rows["value"][canonical])})
    return {**point, "ci": {k: list(v) for k, v in ci.items()}, "episodes": int(len(np.unique(clusters))),
            "phrasings": per_phrasing}


def read_paraphrases(path: str) -> dict[str, list[str]]:
    """A paraphrase file: YAML mapping constraint names to lists of phrasings of their clause. A ``ValueError``
    names an unknown constraint (and the valid ones), a phrasing that is not a non-empty string, or a
    phrasing equal to a canonical clause."""
    from omegaconf import OmegaConf

    from marl_vlcm.envs.offroad.constraints import CONSTRAINT_NAMES, clause

    if not Path(path).is_file():
        raise ValueError(f"prompt_file={path!r} is invalid: no such file")
    data = OmegaConf.to_container(OmegaConf.load(path))
    if not isinstance(data, dict) or not data:
        raise ValueError(f"prompt_file={path!r}: expected a mapping of constraint names to lists of phrasings")
    out = {}
    canonical = {clause(c) for c in CONSTRAINT_NAMES}
    for name, texts in data.items():
        if name not in CONSTRAINT_NAMES:
            raise ValueError(f"prompt_file={path!r}: constraint {name!r} is invalid; valid: "
                             f"{', '.join(CONSTRAINT_NAMES)}")
        if not isinstance(texts, list) or not texts or not all(isinstance(t, str) and t.strip() for t in texts):
            raise ValueError(f"prompt_file={path!r}: {name}: expected a list of non-empty phrasings, got {texts!r}")
        if canonical & set(texts):
            raise ValueError(f"prompt_file={path!r}: {name}: {sorted(canonical & set(texts))} is a canonical clause, "
                             "not a paraphrase")
        out[name] = list(texts)
    return out


def paraphrased(prompt: str, constraint: str, phrasing: str) -> str:
    """``prompt`` (a world's prompt stating ``constraint``) with the constraint's clause replaced by ``phrasing``."""
    from marl_vlcm.envs.offroad.constraints import clause

    canonical = clause(constraint)
    if canonical not in prompt:
        raise ValueError(f"the prompt {prompt!r} does not state constraint {constraint!r} by its clause")
    return prompt.replace(canonical, phrasing)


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
    for split, entry in results["splits"].items():
        para = entry.get("paraphrases")
        if not para:
            continue
        def cell(key: str, spec: str, para=para) -> str:
            return format_with_ci(para[key], para["ci"].get(key), spec)

        lines += ["", f"Paraphrases ({split.upper()}): swapped Spearman under the canonical clauses "
                  f"{cell('swap_spearman', '.3f')}, under the paraphrases {cell('paraphrase_swap_spearman', '.3f')}, "
                  f"difference {cell('paraphrase_gap', '+.3f')}",
                  "", "| constraint | phrasing | Spearman | canonical Spearman | agreement with canonical | clips |",
                  "|---|---|---|---|---|---|"]
        lines += [f"| {p['constraint']} | {p['text']} | {p['spearman']:.3f} | {p['canonical_spearman']:.3f} | "
                  f"{p['agreement']:.3f} | {p['clips']} |" for p in para["phrasings"]]
    return "\n".join(lines)
