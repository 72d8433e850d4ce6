"""``report.md`` of ``marl-vlcm compare``: the prose lives in the templates below (``string.Template``), the
tables come from :func:`markdown_table`, and every figure from ``results.json``'s entries."""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from string import Template
from typing import Any

import numpy as np

from marl_vlcm.experiments.compare.config import (
    VALUE_KEYS,
    CompareConfig,
    CompareTask,
    frames,
    task_critics,
    task_seeds,
)
from marl_vlcm.experiments.stats import LEVEL_TOLERANCE, Interval, improvement_text

REPORT = Template("""# Critic comparison

${partial}MAPPO with each critic on each task, the same frames and hyperparameters for every critic but the critic's \
own (every critic but mlp runs without value normalisation: pretrained critics predict returns on their own scale). \
Scores read `${metric}`${metric_note}; final return: the mean of each run's last ${final_points} point(s). \
Last-quarter gain: the mean of a curve's last quarter of points minus the quarter before, paired over seeds (95% \
t-interval; "climbing" where it lies above 0, "level" where it lies below ${tolerance} of the expert's margin over the \
random policy). Brackets: 95% Student-t intervals over seeds (a bootstrap under-covers over 3 to 5 seeds). AUC: the \
mean return over training (area under the curve / frames). Frames to 90%: the first point at or above 90% of the \
zero-noise expert's return, as censored data: the median over all seeds with the unreached ones counted past the \
budget ("> budget" when fewer than half reach it), and how many reach it. Value quality: the critic's explained \
variance and Spearman against the discounted returns MAPPO's own rollouts realised (episodes ending within a batch; \
unfinished tails excluded), the median over a run's iterations.

${tasks}

${checkpoints}## Results per task

${results}

## Contrasts (paired over seeds)

Each row: the difference a - b of the final return and of the AUC over the seeds both critics ran, with its 95% \
t-interval [in brackets], its family-wise interval {in braces: Bonferroni over the ${family} figures of this table, \
whose intervals all cover their true differences together with 95% probability} and the paired t-test's p-value \
Holm-corrected over the ${family} figures; **declared** where the corrected p is below 0.05. A contrast is given only \
where both critics have all their seeds. "best" is the critic other than mlp with the highest mean on the task's \
verdict basis ("Who won": final return or AUC), chosen after the runs.

${contrasts}

## Who won

Per task, on the final return where the from-scratch critic (mlp-obs, else mlp) has levelled off at the budget \
("level" above), else on the AUC (still climbing, or too noisy to tell): a winner only where the 95% CI of its lead \
over the runner-up excludes 0; nobody where no critic's CI lies above the random policy's return + ${margin} of the \
expert's margin over it.

${verdicts}

## Across tasks (rliable)

Normalised score: (return - random) / (expert - random). IQM: interquartile mean over runs x tasks; mean; optimality \
gap: the mean shortfall below the expert's 1; each with stratified-bootstrap 95% CIs; P(X > mlp): probability of \
improvement (Agarwal et al., 2021). The per-task table above stays the primary result: no aggregate hides a task.

${families}
## Learning curves and value quality

${plots}
""")
EVAL_NOTE = Template(" (the deterministic policy on ${episodes} episodes, ${points} times per run)")
TRAIN_NOTE = " (episodes that ended in each training batch)"
PARTIAL = Template("""**Partial grid**: ${pending} runs not finished yet; every figure below is of the finished runs \
only (finished / planned seeds per task and critic below). The same command without `report_only=true` continues \
the grid.

${table}

""")
FAMILY = Template("""### ${family}

${body}

""")
FAMILY_RUNS = Template("Tasks: ${tasks}; the first ${runs} runs per task of each critic.${tasks_waiting}${waiting}")
TASKS_WAITING = Template(" Tasks not yet here (a critic with runs in the family has fewer than ${min_runs} on them): "
                         "${tasks}.")
WAITING = Template(" Not yet here (${min_runs} runs on every task needed): ${critics}.")


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[Any]]) -> str:
    """A Markdown table: ``header`` cells, then one line per row."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    return "\n".join(lines + ["| " + " | ".join(str(c) for c in row) + " |" for row in rows])


def ci_text(interval: Interval, digits: int = 2) -> str:
    """``value [low, high]``, or ``n/a`` for a value that is not finite."""
    return "n/a" if not np.isfinite(interval.value) else interval.text(digits)


def _number(value: float | None) -> str:
    return "n/a" if value is None else f"{value:.2f}"


def _contrast_rows(tasks: list[CompareTask], results: dict[str, Any]) -> list[list[str]]:
    rows = []
    for task in tasks:
        for name, row in results[task.name].get("contrasts", {}).items():
            pair = f"{row['a']} - {row['b']}"
            if row["waiting"]:
                rows.append([task.name, name, pair, "waiting for seeds", "", ""])
                continue
            cells = []
            for measure in ("final", "auc"):
                c = row[measure]
                cells.append(f"{c['value']:+.2f} [{c['low']:+.2f}, {c['high']:+.2f}] "
                             f"{{{c['family_low']:+.2f}, {c['family_high']:+.2f}}}, Holm p {c['p_holm']:.3f}"
                             + (" **declared**" if c["declared"] else ""))
            rows.append([task.name, name, pair, len(row["seeds"]), *cells])
    return rows


def _family(cfg: CompareConfig, family: str, entry: dict[str, Any], min_runs: int) -> str:
    if "note" in entry:
        return FAMILY.substitute(family=family, body=entry["note"])
    later = entry.get("tasks_waiting") or []
    # the critics the family's tasks run that are not aggregated yet (a task's own `critics` leaves out the rest)
    planned = {c for t in cfg.tasks if t.name in {*entry["tasks"], *later} for c in task_critics(cfg, t)}
    waiting = [c for c in cfg.critics if c in planned and c not in entry["critics"]]
    parts = [FAMILY_RUNS.substitute(tasks=", ".join(entry["tasks"]), runs=entry["runs"],
                                    tasks_waiting=TASKS_WAITING.substitute(min_runs=min_runs, tasks=", ".join(later))
                                    if later else "",
                                    waiting=WAITING.substitute(min_runs=min_runs, critics=", ".join(waiting))
                                    if waiting else "")]
    rows = []
    for critic in entry["critics"]:
        cells = [Interval(**entry[m][name][critic]).text() for m in ("final", "auc")
                 for name in ("iqm", "mean", "optimality_gap")]
        for m in ("final", "auc"):
            p = entry[m].get("probability_of_improvement", {}).get(critic)
            cells.append(Interval(**p).text() if p else "-")
        rows.append([critic, *cells])
    parts.append(markdown_table(["critic", "IQM final", "mean final", "optimality gap final", "IQM AUC", "mean AUC",
                                 "optimality gap AUC", "P(X > mlp) final", "P(X > mlp) AUC"], rows))
    lines = [f"- {critic}: P(X > mlp) = {Interval(**p).text()}: {improvement_text(p)}"
             for critic, p in entry["final"].get("probability_of_improvement", {}).items()]
    if lines:
        parts.append("\n".join(lines))
    if "profiles_plot" in entry:
        parts.append(f"![performance profiles {family}]({entry['profiles_plot']})")
    return FAMILY.substitute(family=family, body="\n\n".join(parts))


def _checkpoints(provenance: dict[str, list[dict[str, Any]]]) -> str:
    """The pretrained critics' table (``results.json["checkpoints"]``), or nothing when none is loaded."""
    rows = [[{"checkpoint": "MA-VLCM", "mlp_checkpoint": "MLP"}[setting], f"`{row['path']}`",
             *("n/a" if row.get(k) is None else row[k] for k in ("steps", "seed")),
             ", ".join(map(str, row["mappo_seeds"])), ", ".join(row.get("tasks", [])) or "all"]
            for setting, entries in provenance.items() for row in entries]
    if not rows:
        return ""
    return ("Pretrained critics (MAPPO seed k loads its task's entry k mod their number):\n\n"
            + markdown_table(["critic", "checkpoint", "pretraining steps", "pretraining seed", "MAPPO seeds",
                              "tasks"], rows) + "\n\n")


def other_settings(other_records: Mapping[str, Sequence[str]]) -> str:
    """The report's note on the kept runs it reads whose records differ from the grid's: how many, and in
    which keys (the most common sets first)."""
    if not other_records:
        return ""
    counts = Counter(tuple(keys) for keys in other_records.values())
    listed = "\n".join(f"- {n} runs: {', '.join(f'`{k}`' for k in keys)}" for keys, n in counts.most_common(8))
    return (f"**Kept runs of other settings**: {len(other_records)} of the runs below were made with a record "
            "that differs from this grid's in the keys listed (`results.json` `other_records` names each run, "
            f"`compare.log` each value); their figures are of the runs as they were made.\n\n{listed}\n\n")


def report(cfg: CompareConfig, tasks: list[CompareTask], results: dict[str, Any], aggregates: dict[str, Any],
           pending: Sequence[str] = (), min_runs: int = 3, contrast_family: int = 0,
           checkpoints: dict[str, list[dict[str, Any]]] | None = None,
           other_records: Mapping[str, Sequence[str]] | None = None) -> str:
    """``report.md``: protocol, references, the pretrained critics, per-task table and who won, aggregates,
    plots; a partial grid (``pending`` runs) says so first, and so do kept runs whose records differ from the
    grid's (``other_records``, report-only mode)."""
    partial = other_settings(other_records or {})
    if pending:
        planned = {t.name: len(task_seeds(cfg, t)) for t in cfg.tasks}
        done = {(t, c): len(r["seeds"]) for t, entry in results.items() for c, r in entry["critics"].items()}
        table = markdown_table(["task", *cfg.critics], [[t.name, *(f"{done.get((t.name, c), 0)} / {planned[t.name]}"
                                                                  if c in task_critics(cfg, t) else "-"
                                                                  for c in cfg.critics)] for t in cfg.tasks])
        partial += PARTIAL.substitute(pending=len(pending), table=table)
    task_rows = [[t.name, t.split.upper(), f"{t.env} {t.overrides or ''}", len(task_seeds(cfg, t)),
                  f"{frames(cfg, t):,}", _number(results[t.name]["references"]["random"]),
                  _number(results[t.name]["references"]["expert"])]
                 for t in tasks]
    result_rows = []
    for task in tasks:
        for critic, c in results[task.name]["critics"].items():
            ev, rho = (Interval(**{k: c["value_quality"][key][k] for k in ("value", "low", "high")})
                       for key in VALUE_KEYS)
            sampled = ci_text(Interval(**c["final_sampled_ci"])) if "final_sampled_ci" in c else "n/a"
            gain = c.get("last_quarter_gain")
            state = " climbing" if c["climbing"] else " level" if c.get("levelled") else ""
            gain_text = "n/a" if gain is None else \
                f"{gain['value']:+.2f} [{gain['low']:+.2f}, {gain['high']:+.2f}]{state}"
            result_rows.append([task.name, critic, len(c["seeds"]), ci_text(Interval(**c["final_ci"])), sampled,
                                ci_text(Interval(**c["auc_ci"])), gain_text, c["frames_to_90_censored"]["median_text"],
                                ci_text(ev), ci_text(rho),
                                f"{np.mean(c['wall_s']):.0f}"])
    note = EVAL_NOTE.substitute(episodes=cfg.eval_episodes, points=cfg.eval_points) \
        if cfg.metric.startswith("eval/") else TRAIN_NOTE
    return REPORT.substitute(
        partial=partial, checkpoints=_checkpoints(checkpoints or {}), metric=cfg.metric, metric_note=note,
        final_points=cfg.final_points,
        tasks=markdown_table(["task", "split", "world", "seeds", "frames", "random policy", "zero-noise expert"],
                             task_rows),
        results=markdown_table(["task", "critic", "seeds", "final return", "final return (sampled policy)", "AUC",
                                "last-quarter gain", "frames to 90% of expert", "EV (MC)", "Spearman (MC)",
                                "wall-clock (s)"], result_rows),
        margin=f"{cfg.learn_margin:.0%}", tolerance=f"{LEVEL_TOLERANCE:.0%}", family=contrast_family,
        contrasts=markdown_table(["task", "contrast", "a - b", "seeds", "final return", "AUC"],
                                 _contrast_rows(tasks, results)),
        verdicts="\n".join(f"- **{t.name}** ({t.split.upper()}), {results[t.name]['basis']['text']}: "
                           f"{results[t.name]['verdict']['text']}" for t in tasks),
        families="".join(_family(cfg, family, entry, min_runs) for family, entry in aggregates.items()),
        plots="\n".join(f"![{t.name}]({t.name}.png)\n" for t in tasks))
