"""``marl-vlcm compare-tables RESULTS``: the critic comparison's tables for benchmarks/README.md, read from a
``compare`` report's ``results.json``.

Per task with all its runs: each critic's figures (seed means [95% CI]) and the task's basis (final return or
AUC, as :mod:`marl_vlcm.experiments.stats` chose it); then one table of the paired contrasts on every such task, each on
that task's basis (**declared** where the Holm-corrected p < 0.05), and the ``rliable`` aggregates of each
task family. The figures are the report's own; this only lays them out.

Run: ``marl-vlcm compare-tables benchmarks/results/compare-paper/results.json`` (the tables go to stdout).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from omegaconf import MISSING


@dataclass
class CompareTablesConfig:
    """Attributes:
        results: a ``compare`` report's ``results.json`` (also the first bare argument: ``marl-vlcm
            compare-tables RESULTS``).
    """

    results: str = MISSING


def validate(cfg: CompareTablesConfig) -> None:
    """Refuse a ``results`` that is not a file."""
    if not Path(cfg.results).is_file():
        raise ValueError(f"results={cfg.results} is not a file; valid: a compare report's results.json")


def interval(ci: dict[str, float], signed: bool = False) -> str:
    """``value [low, high]`` with two decimals, signed for differences."""
    fmt = "{:+.2f}" if signed else "{:.2f}"
    return f"{fmt.format(ci['value'])} [{fmt.format(ci['low'])}, {fmt.format(ci['high'])}]"


def contrast_figure(ci: dict[str, float]) -> str:
    """A contrast's ``value [95% t-interval] {family-wise interval}``."""
    return f"{interval(ci, True)} {{{ci['family_low']:+.2f}, {ci['family_high']:+.2f}}}"


def finished(task: dict[str, Any]) -> bool:
    """Whether the report gave the task a verdict, i.e. every critic has its planned seeds."""
    return task["verdict"]["kind"] != "seeds"


def critic_table(name: str, task: dict[str, Any], seeds: int, frames: int) -> list[str]:
    refs = task["references"]
    basis = {"auc": "on the AUC", "final": "on the final return"}[task["basis"]["measure"]]
    lines = [
        f"**`{name}`** ({task['split']}, {frames:,} frames, {seeds} seeds; random policy {refs['random']:.1f}, "
        f"zero-noise expert {refs['expert']:.1f}; judged {basis}):",
        "",
        "| critic | final return | sampled policy | AUC | last-quarter gain | reach 90% | on-policy EV | s/run |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for critic, row in task["critics"].items():
        gain = row.get("last_quarter_gain")
        reached = row["frames_to_90_censored"]
        wall = sum(row["wall_s"]) / len(row["wall_s"])
        lines.append(
            f"| `{critic}` | {interval(row['final_ci'])} | {interval(row['final_sampled_ci'])} | "
            f"{interval(row['auc_ci'])} | {interval(gain, True) if gain else 'n/a'} | "
            f"{reached['reached']}/{reached['seeds']} | {row['value_quality']['train/value_ev_mc']['value']:.2f} | "
            f"{wall:.0f} |"
        )
    lines += ["", f"Verdict: {task['verdict']['text']}.", ""]
    return lines


def contrast_table(tasks: dict[str, dict[str, Any]]) -> list[str]:
    names = list(dict.fromkeys(n for t in tasks.values() for n in t["contrasts"]))
    headers = []
    for name in names:
        pairs = {
            (t["contrasts"][name]["a"], t["contrasts"][name]["b"]) for t in tasks.values() if name in t["contrasts"]
        }
        if len(pairs) == 1:
            a, b = pairs.pop()
            headers.append(f"{name}: `{a}` - `{b}`")
        else:
            headers.append(name)
    lines = ["| task (basis) | " + " | ".join(headers) + " |", "|---|" + "---|" * len(names)]
    for task_name, task in tasks.items():
        measure = task["basis"]["measure"]
        cells = []
        for name, header in zip(names, headers):
            row = task["contrasts"].get(name)
            if row is None:
                cells.append("-")
                continue
            ci = row[measure]
            figure = contrast_figure(ci)
            text = figure if ":" in header else f"`{row['a']}` - `{row['b']}`: {figure}"
            cells.append(f"**{text}**" if ci["declared"] else f"{text} (p {ci['p_holm']:.3f})")
        lines.append(f"| `{task_name}` ({measure}) | " + " | ".join(cells) + " |")
    return lines


def aggregate_table(aggregate: dict[str, Any]) -> list[str]:
    lines = []
    for family, agg in aggregate.items():
        for measure in ("auc", "final"):
            if measure not in agg:
                continue
            iqm, gap = agg[measure]["iqm"], agg[measure]["optimality_gap"]
            lines += [
                f"`{family}` over {', '.join(f'`{t}`' for t in agg['tasks'])} ({agg['runs']} runs per task), "
                f"normalised {measure}:",
                "",
                "| critic | IQM | mean | optimality gap |",
                "|---|---|---|---|",
            ]
            for critic in agg["critics"]:
                lines.append(
                    f"| `{critic}` | {interval(iqm[critic])} | {interval(agg[measure]['mean'][critic])} | "
                    f"{interval(gap[critic])} |"
                )
            lines.append("")
    return lines


def tables(report: dict[str, Any]) -> str:
    """The tables of a ``compare`` report (its ``results.json``, read): per finished task, the contrasts, the
    aggregates."""
    configs = {t["name"]: t for t in report["config"]["tasks"]}
    budgets = report["config"]["budgets"]
    seeds = {n: len(c["seeds"] or report["config"]["seeds"]) for n, c in configs.items()}
    done = {n: t for n, t in report["tasks"].items() if finished(t)}
    lines: list[str] = []
    for name, task in done.items():
        frames = configs[name]["total_frames"] or budgets[configs[name]["env"].split("-")[0]]
        lines += critic_table(name, task, seeds[name], frames)
    if done:
        lines += [f"Paired contrasts (95% t-interval [brackets], family-wise interval {{braces}}; "
                  f"Holm over {report['contrast_family']} figures):", ""]
        lines += contrast_table(done) + [""]
    lines += aggregate_table(report["aggregate"])
    return "\n".join(lines)


def run(cfg: CompareTablesConfig) -> str:
    """Print the tables of ``cfg.results`` (and return them)."""
    validate(cfg)
    text = tables(json.loads(Path(cfg.results).read_text()))
    print(text)
    return text


def register_configs() -> None:
    """Store :class:`CompareTablesConfig` as Hydra's ``compare-tables`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="compare-tables", node=CompareTablesConfig)
