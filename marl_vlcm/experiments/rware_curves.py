"""``marl-vlcm rware-curves``: MAPPO learning curves on RWARE at the published scale: ``preset=rware``, 20M
frames, several seeds.

Each run is ``marl-vlcm train env=<world> preset=rware seed=<k> run_dir=<root>/<world>/seed<k>``, run by the
grid runner (:mod:`marl_vlcm.experiments.grid`; these runs carry no record: the train job checks a resumed run's saved
config itself): it starts the runs that have not started, resumes (``resume=true``) those with a checkpoint
and skips finished ones, one after the other (or ``parallel`` at a time, one OpenMP thread each), so the
same command continues the grid after an interruption, run by run and iteration by iteration (a run
checkpoints every 10 iterations). ``report=true``
only reads what the runs have logged so far and writes ``benchmarks/results/rware_curves.json`` and
``rware_curves.png``: per world the deterministic evaluation return (16 episodes every 1M frames) and the
training return, per seed and as the mean over seeds with a 95% bootstrap band (over seeds), beside the
zero-noise scripted expert's return (16 seeded episodes) and 60% of it. Team return is this project's (sum
over steps of the mean per-agent reward); the JSON also gives it summed over agents, EPyMARL's convention
(``x n_agents``), and the last evaluation of every run as a share of the expert's.

``actor`` picks the policy: ``mlp`` (feed-forward, ``actor.rnn=false``; runs in
``benchmarks/runs/rware-curves``, results ``rware_curves.*``) or ``gru`` (``actor.rnn=true``;
``benchmarks/runs/rware-curves-gru``, ``rware_curves_gru.*``); ``rware_curves_actors.png`` puts the two
actors' mean curves side by side. The run folders are tracked by git, so a fresh clone resumes them.

Run: ``OMP_NUM_THREADS=1 marl-vlcm rware-curves`` (about 1.5 h per run on one free core); ``... report=true`` to
refresh the JSON and the plot from partial runs.
"""

from __future__ import annotations

import csv
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from marl_vlcm.experiments.grid import CHECKOUT, override
from marl_vlcm.experiments.results import RESULTS, check_choice, shell_override, write_results
from marl_vlcm.validation import check_positive

# committed run folders (config, CSV logs, last checkpoint): a fresh clone continues the runs where they stopped
RUNS = CHECKOUT / "benchmarks" / "runs"
WORLDS = ("rware-tiny-2ag", "rware-tiny-4ag")
# actor -> (train settings on top of preset=rware, runs folder, results name)
ACTORS = {"mlp": ({"actor.rnn": False}, "rware-curves", "rware_curves"),
          "gru": ({"actor.rnn": True}, "rware-curves-gru", "rware_curves_gru")}
ACTOR_NAMES = {"mlp": "feed-forward", "gru": "GRU"}


@dataclass
class RwareCurvesConfig:
    """The grid and report of ``marl-vlcm rware-curves``.

    Attributes:
        worlds: the RWARE worlds (default :data:`WORLDS`).
        seeds: the seeds of every world.
        actor: the policy (:data:`ACTORS`): ``mlp`` (feed-forward) or ``gru``.
        root: the runs folder (``None``: ``benchmarks/runs/rware-curves[-gru]`` of the checkout, tracked by git).
        total_frames: each run's budget (20M: the preset's own).
        parallel: runs at a time (one core each).
        report: only write the JSON and plot of the runs so far.
    """

    worlds: list[str] = field(default_factory=lambda: list(WORLDS))
    seeds: list[int] = field(default_factory=lambda: [0, 1, 2])
    actor: str = "mlp"
    root: str | None = None
    total_frames: int = 20_000_000
    parallel: int = 1
    report: bool = False


def validate(cfg: RwareCurvesConfig) -> None:
    """Refuse an actor out of :data:`ACTORS` and a budget or parallelism that is not positive."""
    check_choice("actor", cfg.actor, list(ACTORS))
    check_positive("total_frames", cfg.total_frames, "int")
    check_positive("parallel", cfg.parallel, "int")


def run_dir(root: Path, world: str, seed: int) -> Path:
    return root / world / f"seed{seed}"


def train_config(world: str, seed: int, directory: Path, total_frames: int,
                 actor: str = "mlp") -> tuple[Any, dict[str, str]]:
    """The resolved train config of one run and its group choices: ``env=<world> preset=rware`` composed once,
    with the actor's, seed's, folder's and budget's settings merged in."""
    from marl_vlcm import configs

    base, choices = configs.compose("train", [f"env={world}", "preset=rware"])
    settings = {**ACTORS[actor][0], "seed": seed, "run_dir": str(directory), "total_frames": total_frames}
    return configs.merged(base, settings), choices


def grid_runs(root: Path, worlds: list[str], seeds: list[int], total_frames: int, actor: str) -> list:
    """The runs of the grid, seed by seed: each a train step started from its config, resumed from its
    ``checkpoint.pt``."""
    from marl_vlcm.experiments.grid import GridRun, Step

    runs = []
    for seed in seeds:
        for world in worlds:
            directory = run_dir(root, world, seed)
            config, choices = train_config(world, seed, directory, total_frames, actor)
            step = Step.of("train", config, choices, directory / "summary.json", directory / "train.log",
                           directory / "checkpoint.pt")
            runs.append(GridRun(f"{world}/seed{seed}", directory, [step]))
    return runs


def read_scalar(directory: Path, key: str) -> list[tuple[int, float]]:
    """``(frames, value)`` rows the CSV logger wrote for ``key`` (e.g. ``eval/team_return``)."""
    path = directory / "csv" / "scalars" / f"{key}.csv"
    if not path.exists():
        return []
    with path.open() as f:
        return [(int(float(row[0])), float(row[1])) for row in csv.reader(f) if len(row) == 2]


def bootstrap_band(values: np.ndarray, resamples: int = 2000) -> tuple[float, float]:
    """95% percentile bootstrap band of the mean over ``values`` (one per seed): ``stats.bootstrap_mean``."""
    from marl_vlcm.experiments.stats import bootstrap_mean

    interval = bootstrap_mean(np.asarray(values, np.float64), resamples)
    return float(interval.low), float(interval.high)


def expert_return(root: Path, world: str) -> float:
    """The zero-noise scripted expert's mean team return on ``world`` (16 seeded episodes, cached in ``root``)."""
    from marl_vlcm.experiments.compare.references import reference_returns

    return reference_returns(world, {}, None, 16, root / "references.json")["expert"]


def report(root: Path, worlds: list[str], seeds: list[int], total_frames: int, recorded: dict | None = None) -> dict:
    """Curves of every run so far, per seed and aggregated over the seeds that reached each point; the
    last evaluation of each finished run against the expert. A run with no folder under ``root`` keeps its
    entry in ``recorded`` (the curves of the results JSON written before), so a report never drops a run
    whose folder is not on this machine."""
    from marl_vlcm.envs import make_config

    root.mkdir(parents=True, exist_ok=True)
    out: dict = {}
    for world in worlds:
        n_agents, expert = make_config(world).n_agents, expert_return(root, world)
        runs = {}
        for seed in seeds:
            directory = run_dir(root, world, seed)
            train = read_scalar(directory, "train/team_return")
            if not train:
                kept = (recorded or {}).get(world, {}).get("runs", {}).get(str(seed))
                if kept is not None:
                    runs[seed] = kept
                continue
            runs[seed] = {"frames": train[-1][0], "finished": (directory / "summary.json").exists(),
                          "eval": read_scalar(directory, "eval/team_return"),
                          # the training return (32 episodes per iteration), averaged over 1M-frame bins
                          "train_binned": binned(train, 1_000_000)}
        entry: dict = {"runs": runs, "target_frames": total_frames, "n_agents": n_agents,
                       "expert": round(expert, 3), "expert_summed": round(expert * n_agents, 3),
                       "target_60": round(0.6 * expert, 3)}
        # the final return is a claim about the target budget: finished runs only
        last = {seed: r["eval"][-1] for seed, r in runs.items() if r["finished"] and r["eval"]}
        if last:
            values = np.array([v for _, v in last.values()])
            low, high = bootstrap_band(values)
            entry["last_eval"] = {
                "per_seed": {seed: {"frames": f, "team_return": v, "summed": round(v * n_agents, 3),
                                    "share_of_expert": round(v / expert, 3)} for seed, (f, v) in last.items()},
                "mean": round(float(values.mean()), 3), "ci95": [round(low, 3), round(high, 3)],
                "mean_summed": round(float(values.mean()) * n_agents, 3),
                "share_of_expert": round(float(values.mean()) / expert, 3), "seeds": len(values)}
        entry["in_progress"] = {seed: r["frames"] for seed, r in runs.items() if not r["finished"]}
        if any(r["eval"] for r in runs.values()):
            entry["eval_mean"] = mean_curve([r["eval"] for r in runs.values()])
        out[world] = entry
    return out


def mean_curve(curves: list[list[tuple[int, float]]]) -> dict:
    """Mean and 95% bootstrap band at every evaluation point, over the seeds that reached that point."""
    by_frames: dict[int, list[float]] = {}
    for curve in curves:
        for frames, value in curve:
            by_frames.setdefault(frames, []).append(value)
    out: dict = {"frames": [], "mean": [], "ci95_low": [], "ci95_high": [], "seeds": []}
    for frames, values in sorted(by_frames.items()):
        low, high = bootstrap_band(np.array(values))
        out["frames"].append(frames)
        out["mean"].append(round(float(np.mean(values)), 3))
        out["ci95_low"].append(round(low, 3))
        out["ci95_high"].append(round(high, 3))
        out["seeds"].append(len(values))
    return out


def binned(rows: list[tuple[int, float]], width: int) -> list[tuple[int, float]]:
    """Mean of ``rows`` per ``width``-frame bin, keyed by the bin's last frame."""
    bins: dict[int, list[float]] = {}
    for frames, value in rows:
        bins.setdefault(-(-frames // width) * width, []).append(value)
    return [(end, round(float(np.mean(v)), 4)) for end, v in sorted(bins.items())]


def seed_count(seeds: list[int]) -> str:
    """``"1 seed"``, ``"2 seeds"`` or ``"1-3 seeds"``: how many seeds the points of a mean curve average."""
    if min(seeds) == max(seeds):
        return f"{seeds[0]} seed" + ("s" if seeds[0] > 1 else "")
    return f"{min(seeds)}-{max(seeds)} seeds"


def expert_lines(ax, entry: dict) -> None:
    """The zero-noise scripted expert's return and 60% of it."""
    ax.axhline(entry["expert"], color="tab:green", ls="--", lw=1, label="scripted expert (zero noise)")
    ax.axhline(entry["target_60"], color="tab:green", ls=":", lw=1, label="60% of the expert")


def finish(fig, axes, path: Path) -> None:
    """Grid and legend on every axis, then the figure written to ``path`` atomically."""
    import matplotlib.pyplot as plt

    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    tmp = path.with_suffix(".tmp.png")
    fig.savefig(tmp, dpi=110)
    os.replace(tmp, path)
    plt.close(fig)


def plot(curves: dict, path: Path, title: str = "MAPPO") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(curves), figsize=(6 * len(curves), 4), squeeze=False)
    for ax, (world, entry) in zip(axes[0], curves.items()):
        for seed, run in entry["runs"].items():
            if run["eval"]:
                ax.plot(*zip(*run["eval"]), "o-", ms=3, lw=1, alpha=0.5, label=f"seed {seed} (eval)")
            ax.plot(*zip(*run["train_binned"]), lw=1, alpha=0.5, ls="--", label=f"seed {seed} (train)")
        if "eval_mean" in entry:
            mean = entry["eval_mean"]
            ax.plot(mean["frames"], mean["mean"], "k-", lw=2,
                    label=f"eval mean ({seed_count(mean['seeds'])} per point)")
            ax.fill_between(mean["frames"], mean["ci95_low"], mean["ci95_high"], color="k", alpha=0.15)
        expert_lines(ax, entry)
        ax.set(xlabel="frames (env steps)", ylabel="team return (mean over agents)",
               title=f"{title} on {world}", xlim=(0, entry["target_frames"]))
        n = entry["n_agents"]
        summed = ax.secondary_yaxis("right", functions=(lambda y, n=n: y * n, lambda y, n=n: y / n))
        summed.set_ylabel(f"summed over the {n} agents (EPyMARL)")
    finish(fig, axes[0], path)


def plot_actors(path: Path) -> None:
    """The mean evaluation curve (95% band over seeds) of every actor with results, per world, on one axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    results = {actor: json.loads((RESULTS / f"{name}.json").read_text())["curves"]
               for actor, (_, _, name) in ACTORS.items() if (RESULTS / f"{name}.json").exists()}
    worlds = list(dict.fromkeys(w for curves in results.values() for w in curves))
    fig, axes = plt.subplots(1, len(worlds), figsize=(6 * len(worlds), 4), squeeze=False)
    for ax, world in zip(axes[0], worlds):
        entry = next(curves[world] for curves in results.values() if world in curves)
        for actor, curves in results.items():
            mean = curves.get(world, {}).get("eval_mean")
            if mean:
                line, = ax.plot(mean["frames"], mean["mean"], "-", lw=2,
                                label=f"{ACTOR_NAMES[actor]} actor ({seed_count(mean['seeds'])} per point)")
                ax.fill_between(mean["frames"], mean["ci95_low"], mean["ci95_high"], color=line.get_color(), alpha=0.2)
        expert_lines(ax, entry)
        ax.set(xlabel="frames (env steps)", ylabel="deterministic team return (mean over agents)",
               title=f"MAPPO on {world}: feed-forward and GRU actors", xlim=(0, entry["target_frames"]))
    finish(fig, axes[0], path)


def run(cfg: RwareCurvesConfig) -> None:
    """Run (unless ``report=true``) the grid, then write the curves' JSON and plots."""
    validate(cfg)
    args = cfg
    settings, folder, name = ACTORS[args.actor]
    root = Path(args.root) if args.root else RUNS / folder
    from marl_vlcm.experiments.grid import run_grid

    run_grid(grid_runs(root, args.worlds, args.seeds, args.total_frames, args.actor), parallel=args.parallel, threads=1,
             report_only=args.report, desc="rware curves")
    previous = RESULTS / f"{name}.json"
    recorded = json.loads(previous.read_text())["curves"] if previous.exists() else {}
    # a run over some worlds or seeds reports them beside the ones already recorded, never instead of them
    worlds = list(dict.fromkeys([*args.worlds, *recorded]))
    seeds = sorted({*args.seeds, *(int(s) for entry in recorded.values() for s in entry["runs"])})
    curves = report(root, worlds, seeds, args.total_frames, recorded)
    command_line = "OMP_NUM_THREADS=1 marl-vlcm rware-curves " + " ".join(
        [shell_override("actor", args.actor), shell_override("worlds", worlds), shell_override("seeds", seeds),
         shell_override("total_frames", args.total_frames)])
    overrides = [override(key, value) for key, value in settings.items()]
    path = write_results(name, {"command": command_line, "preset": "rware", "overrides": overrides,
                                "curves": curves})
    plot(curves, RESULTS / f"{name}.png", f"MAPPO ({ACTOR_NAMES[args.actor]} actor)")
    plot_actors(RESULTS / "rware_curves_actors.png")
    print(f"wrote {path}, {RESULTS / f'{name}.png'} and {RESULTS / 'rware_curves_actors.png'}")


def register_configs() -> None:
    """Store :class:`RwareCurvesConfig` as Hydra's ``rware-curves`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="rware-curves", node=RwareCurvesConfig)
