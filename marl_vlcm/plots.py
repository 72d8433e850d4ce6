"""Learning-curve plots: one PNG per run, one per sweep (mean and spread over seeds)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from marl_vlcm.io import atomic_path  # noqa: E402


def plot_run(history: list[dict], path: str | Path, title: str) -> Path:
    """Team return against frames for one run."""
    frames = [h["frames"] for h in history]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.plot(frames, [h.get("train/team_return", np.nan) for h in history], label="train (stochastic)")
    evals = [(h["frames"], h["eval/team_return"]) for h in history if "eval/team_return" in h]
    if evals:
        ax.plot(*zip(*evals), "o-", label="eval (deterministic)")
    ax.set(xlabel="frames", ylabel="team return", title=title)
    ax.grid(alpha=0.3)
    ax.legend()
    return save_figure(fig, path)


def plot_return_spectrum(worlds: dict[str, tuple[list[str], list[dict]]], path: str | Path) -> Path:
    """Histogram of episode team returns per policy level, one panel per world.

    ``worlds`` maps a world name to ``(level names, records)``, records being per-episode dicts with
    ``level`` (an index into the names) and ``return``.
    """
    fig, axes = plt.subplots(1, len(worlds), figsize=(6 * len(worlds), 4), squeeze=False)
    for ax, (world, (levels, records)) in zip(axes[0], worlds.items()):
        returns = np.array([r["return"] for r in records])
        bins = np.histogram_bin_edges(returns, bins=min(30, max(5, len(returns) // 2)))
        for lv, level in enumerate(levels):
            mine = [r["return"] for r in records if r["level"] == lv]
            ax.hist(mine, bins=bins, alpha=0.55, label=f"L{lv} {level} (n={len(mine)})")
        ax.set(xlabel="episode team return", ylabel="episodes", title=world)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_losses(history: list[dict], path: str | Path) -> Path:
    """Every ``loss/*`` term against the optimizer step (log scale)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    steps = [h["step"] for h in history]
    for key in sorted({k for h in history for k in h if k.startswith("loss/")}):
        ax.plot(steps, [max(h.get(key, np.nan), 1e-8) for h in history], label=key[5:])
    ax.set(xlabel="step", ylabel="loss", yscale="log", title="MA-VLCM pretraining")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_value_scatter(panels: dict[str, tuple[np.ndarray, np.ndarray]], path: str | Path) -> Path:
    """Predicted against true discounted return, one panel per (split, world family)."""
    fig, axes = plt.subplots(1, len(panels), figsize=(4 * len(panels), 4), squeeze=False)
    for ax, (title, (truth, pred)) in zip(axes[0], panels.items()):
        ax.scatter(truth, pred, s=8, alpha=0.6)
        low, high = float(min(truth.min(), pred.min())), float(max(truth.max(), pred.max()))
        ax.plot([low, high], [low, high], "k--", lw=1)
        ax.set(xlabel="true return", ylabel="predicted value", title=title)
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def plot_curves(groups: dict[str, list[list[dict]]], path: str | Path, title: str,
                key: str = "train/team_return") -> Path:
    """Mean ± std over seeds of ``key`` against frames, one line per group (e.g. per critic)."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curves in groups.items():
        length = min(len(c) for c in curves)
        frames = np.array([p["frames"] for p in curves[0][:length]])
        values = np.array([[p.get(key, np.nan) for p in c[:length]] for c in curves])
        mean, std = np.nanmean(values, 0), np.nanstd(values, 0)
        ax.plot(frames, mean, label=f"{label} (n={len(curves)})")
        ax.fill_between(frames, mean - std, mean + std, alpha=0.2)
    ax.set(xlabel="frames", ylabel=key, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return save_figure(fig, path)


def plot_variant_boxes(evaluations: dict[str, dict], path: str | Path) -> Path:
    """Box plots of Spearman and MSE per model variant, each box over the worlds of every split of its
    ``evaluate-critic`` results (MSE on a log axis: the worlds' reward scales differ 30x)."""
    fig, axes = plt.subplots(1, 2, figsize=(max(6, 2.2 * len(evaluations)), 4))
    for ax, key, label in ((axes[0], "spearman", "Spearman rho"), (axes[1], "mse", "MSE")):
        data = [[m[key] for entry in e["splits"].values() for m in entry["worlds"].values() if np.isfinite(m[key])]
                for e in evaluations.values()]
        ax.boxplot(data, showmeans=True)
        ax.set_xticks(range(1, len(data) + 1), list(evaluations), rotation=20, fontsize=8)
        ax.set(ylabel=label, title=f"{label} over worlds (ID and OOD)")
        if key == "mse":
            ax.set_yscale("log")
        ax.grid(alpha=0.3)
    return save_figure(fig, path)


def save_figure(fig, path: str | Path) -> Path:
    """Write ``fig`` to ``path`` atomically (parents created, layout tightened, 120 dpi) and close it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.tight_layout()
    with atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=120)
    plt.close(fig)
    return path


def plot_bands(panels: list[tuple[str, dict[str, tuple]]], path: str | Path, title: str,
               references: dict[str, float] | None = None) -> Path:
    """Side-by-side panels of curves with 95% CI bands: each panel is ``(y label, {label: (frames, mean,
    low, high, n)})``; ``references`` (e.g. ``{"expert": 26.0, "random": -3.1}``) are dashed lines on the
    first panel."""
    fig, axes = plt.subplots(1, len(panels), figsize=(5.2 * len(panels), 3.8), squeeze=False)
    for i, (ax, (ylabel, curves)) in enumerate(zip(axes[0], panels)):
        for label, (frames, mean, low, high, n) in curves.items():
            if len(frames) == 0:
                continue
            line, = ax.plot(frames, mean, label=f"{label} (n={n})")
            ax.fill_between(frames, low, high, alpha=0.2, color=line.get_color())
        if i == 0:
            for name, value in (references or {}).items():
                if value is not None and np.isfinite(value):
                    ax.axhline(value, ls="--", lw=1, color="k" if name == "expert" else "grey", label=name)
        ax.set(xlabel="frames", ylabel=ylabel)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.suptitle(title)
    return save_figure(fig, path)
