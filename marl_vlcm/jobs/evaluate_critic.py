"""``marl-vlcm evaluate-critic checkpoint=DIR``: value estimation against ground-truth discounted returns
(the paper's Table II): Spearman, MSE, MAE, bias, interval width (MPIW) with its coverage (PICP) and
s/iteration, per world and world family, in- and out-of-distribution.

Every figure comes with a 95% bootstrap interval resampled by episode (:mod:`marl_vlcm.stats`): the clips
of one episode are correlated, so the episodes, not the clips, are the independent draws. Test clips are
spread evenly over a world's episodes (``clips // episodes`` or one more each). ``adapt_episodes`` adds
the coverage of a new world when its conformal margin is recalibrated on its first ``k`` episodes (the way
a critic is deployed to a new task), measured on the world's later episodes.

``prompt_swap=true`` also values every test clip of a world with task constraints under every other prompt
of its family and under an empty prompt, against its exact counterfactual returns (:mod:`marl_vlcm.prompt_swap`).
``checkpoint`` is the checkpoint of any critic ``marl-vlcm pretrain critic=<name>`` trains: its
``config.json`` names the critic (:func:`marl_vlcm.critics.checkpoint.checkpoint_critic`), whose pretrained
model (:class:`~marl_vlcm.critics.pretrained.PretrainedCritic`, found in the critic registry) loads it, says
how its clips are cut and values them. A critic without an interval (the observation-MLP controls, with or
without the one-hot constraint code; a plugin critic's value model) is valued on the same clips: its PICP and
MPIW are ``NaN`` in ``evaluation.json`` (``"interval": false``) and ``n/a`` in the table, which is titled by
the critic's kind, not as an MA-VLCM.
"""

from __future__ import annotations

import dataclasses
import json
import random
import re
import time
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import MISSING

from marl_vlcm.io import atomic_path, read_json
from marl_vlcm.jobs.prompt_swap import (
    CSV_EMPTY,
    paraphrase_results,
    prompt_swap_results,
    prompt_swap_table,
    read_paraphrases,
)

METRICS = ("spearman", "mse", "mae", "bias", "mpiw", "picp")


@dataclass
class EvaluateCriticConfig:
    """Attributes:
        checkpoint: a pretrained critic's checkpoint folder (``<pretrain run_dir>/checkpoint``, of any
            critic: its ``config.json`` names it) or hub id.
        splits: split name -> dataset (or split) directories, e.g. ``{id: [...], ood: [...]}``; a split given
            ``[]`` is left out (``splits.ood=[]``: no OOD split). ``splits={id: [...]}`` on the command line
            merges with the default splits (its ``ood`` stays), so drop one with ``splits.ood=[]``.
        clips: test clips per world, spread evenly over its episodes (anchors seeded per episode).
        batch_size: clips per forward (one "iteration" of the s/iteration column).
        backbone: load the backbone from here instead of the checkpoint's (e.g. a local copy; an MA-VLCM's
            only).
        bootstrap_resamples / confidence: the episode-bootstrap intervals of every figure (seeded by ``seed``).
        adapt_episodes: numbers ``k`` of a world's first episodes (by collection index) whose clips
            recalibrate its split-conformal margin (``0``: the checkpoint's ID margin); each ``k`` is
            scored on the world's episodes from ``max(adapt_episodes)`` on, so all ``k`` share one test
            set and no calibration episode is tested. ``[]``: no adaptation table.
        adapt_clips_per_episode: calibration clips drawn from each of those first episodes.
        prompt_swap: add the prompt-swap figures (per world and per constraint kind) of the worlds whose data
            store decomposed rewards; the others are skipped with a warning.
        prompt_file: with ``prompt_swap``, a YAML paraphrase set (constraint name -> phrasings of its clause,
            e.g. ``pkg://marl_vlcm.conf/paraphrases/dev.yaml``'s file): every prompt-swap clip is also valued
            under each phrasing, and the paraphrase figures are added (:mod:`marl_vlcm.jobs.prompt_swap`).
    """

    checkpoint: str = MISSING
    splits: dict[str, list[str]] = field(default_factory=lambda: {"id": ["runs/data/id-test-seed1"],
                                                                  "ood": ["runs/data/ood-test-seed2"]})
    clips: int = 200
    batch_size: int = 8
    seed: int = 0
    backbone: str | None = None
    bootstrap_resamples: int = 2000
    confidence: float = 0.95
    adapt_episodes: list[int] = field(default_factory=lambda: [0, 1, 2, 5])
    adapt_clips_per_episode: int = 16
    prompt_swap: bool = False
    prompt_file: str | None = None
    run_dir: str = "${checkpoint}/../evaluation"

    def __post_init__(self) -> None:
        if self.clips < 1:
            raise ValueError(f"clips={self.clips} is invalid: expected an int >= 1")
        if self.bootstrap_resamples < 1:
            raise ValueError(f"bootstrap_resamples={self.bootstrap_resamples} is invalid: expected an int >= 1")
        if not 0.0 < self.confidence < 1.0:
            raise ValueError(f"confidence={self.confidence} is invalid: expected a float in (0, 1)")
        if any(k < 0 for k in self.adapt_episodes) or len(set(self.adapt_episodes)) != len(self.adapt_episodes):
            raise ValueError(f"adapt_episodes={list(self.adapt_episodes)} is invalid: expected distinct ints >= 0")
        if self.adapt_clips_per_episode < 1:
            raise ValueError(f"adapt_clips_per_episode={self.adapt_clips_per_episode} is invalid: expected >= 1")
        if self.prompt_file is not None:
            if not self.prompt_swap:
                raise ValueError(f"prompt_file={self.prompt_file!r} is read with prompt_swap=true only")
            from marl_vlcm.jobs.prompt_swap import read_paraphrases

            read_paraphrases(self.prompt_file)


def value_metrics(pred: np.ndarray, truth: np.ndarray, lower: np.ndarray, upper: np.ndarray) -> dict[str, float]:
    """Spearman rho, MSE, MAE, bias (mean of ``pred - truth``: the paper's constant offset), MPIW and PICP
    of predictions against ground truth."""
    from scipy.stats import spearmanr

    rho = float(spearmanr(pred, truth).statistic) if len(pred) > 1 and np.ptp(truth) > 0 else float("nan")
    return {"spearman": rho, "mse": float(np.mean((pred - truth) ** 2)), "mae": float(np.mean(np.abs(pred - truth))),
            "bias": float(np.mean(pred - truth)),
            "mpiw": float(np.mean(upper - lower)), "picp": float(np.mean((truth >= lower) & (truth <= upper))),
            "clips": int(len(pred))}


def metrics_with_ci(pred: np.ndarray, truth: np.ndarray, lower: np.ndarray, upper: np.ndarray, episodes: np.ndarray,
                    *, resamples: int, confidence: float, seed: int) -> dict[str, Any]:
    """:func:`value_metrics` plus ``ci`` (``{metric: [lo, hi]}``, the episode-bootstrap interval) and
    ``episodes`` (how many clusters the clips came from)."""
    from marl_vlcm.metrics import cluster_bootstrap

    point = value_metrics(pred, truth, lower, upper)
    ci = cluster_bootstrap(lambda i: {k: v for k, v in value_metrics(pred[i], truth[i], lower[i], upper[i]).items()
                                      if k in METRICS}, episodes, resamples=resamples, confidence=confidence, seed=seed)
    return {**point, "episodes": int(len(np.unique(episodes))), "ci": {k: list(v) for k, v in ci.items()}}


def episode_index(meta: dict[str, Any]) -> int:
    """An episode's collection index (``collect`` stores it; older data: the ``-E<i>`` suffix of its key)."""
    if "episode" in meta:
        return int(meta["episode"])
    found = re.search(r"-E(\d+)$", str(meta.get("key", "")))
    if found is None:
        raise ValueError(f"episode {meta.get('key')!r} has no collection index (meta 'episode' or key '-E<i>')")
    return int(found.group(1))


def load_pretrained(checkpoint: str, backbone: str | None = None):
    """The pretrained critic of a checkpoint folder or hub id, through the critic registry: the critic its
    ``config.json`` names, loaded by that critic's pretrained model (``backbone``: an MA-VLCM's backbone
    from another source), in eval mode; a ``ValueError`` when its tensors are not finite."""
    from marl_vlcm.checkpoint import non_finite_tensors
    from marl_vlcm.critics.checkpoint import checkpoint_critic, resolve
    from marl_vlcm.critics.registry import pretrained_class

    directory = resolve(checkpoint)
    model = pretrained_class(checkpoint_critic(directory)).from_pretrained(
        directory, overrides={"backbone": backbone} if backbone else None)
    bad = non_finite_tensors(model.pretrained_state())
    if bad:  # a hub checkpoint, checked once loaded (a folder was checked by validate)
        raise ValueError(f"checkpoint {checkpoint} holds {len(bad)} non-finite tensor(s) ({', '.join(bad[:4])}); "
                         "refusing to evaluate it")
    return model.eval()


def clip_estimates(model, batch) -> dict[str, torch.Tensor]:
    """Value and interval ``[B]`` of each clip's valued step (a pretrained critic's ``value_clips``)."""
    return model.value_clips(batch)


def held_out_anchors(episode, count: int, seed: int) -> list[int]:
    """The ``count`` test anchors of an episode, drawn as :func:`predict` draws them (seeded by its key), so
    the prompt swap values the same clips as the main table."""
    draw = random.Random(zlib.crc32(f"{seed}/{episode.meta['key']}".encode()))
    return sorted(draw.sample(range(episode.steps), min(int(count), episode.steps)))


def clip_allocation(episodes: int, clips: int, seed: int) -> np.ndarray:
    """Test clips of each episode index: ``clips // episodes`` each, and one more for ``clips % episodes``
    episodes drawn at random (seeded), so no episode holds more than one clip above another."""
    counts = np.full(episodes, clips // episodes, dtype=int)
    counts[np.random.default_rng(seed).choice(episodes, clips % episodes, replace=False)] += 1
    return counts


def clip_config(card: dict[str, Any], seed: int, frames: bool = True):
    """The clips of a pretrained critic whose :meth:`clip_settings` are ``card`` (``horizon``, ``convention``,
    ``gamma``, ``actions``, ``constant_prompt``), for evaluation: no bootstrap, in order, seeded."""
    from marl_vlcm.data import ClipConfig

    return ClipConfig(horizon=card["horizon"], convention=card["convention"], gamma=card["gamma"],
                      actions=card.get("actions", "current"), bootstrap=False, shuffle_buffer=0, seed=seed,
                      constant_prompt=card.get("constant_prompt"), frames=frames)


@torch.no_grad()
def predict(model, card: dict[str, Any], dirs: list[str], clips: int, batch_size: int, seed: int,
            adapt_first: int = 0, adapt_clips: int = 16) -> dict[str, Any]:
    """Predictions, truths and timings of each world in ``dirs``: ``clips`` test clips spread over its
    episodes, and ``adapt_clips`` calibration clips from each of its first ``adapt_first`` episodes.

    Returns ``{"worlds": {name: {"family", "test": arrays, "adapt": arrays}}, "s_per_iteration", "s_per_clip"}``
    with arrays ``pred, truth, lower, upper`` (float) and ``episode`` (collection index) per clip."""
    from tqdm import tqdm

    from marl_vlcm.data import ClipDataset, collate_clips, episode_clips

    per_world: dict[str, dict[str, Any]] = {}
    seconds, batches = 0.0, 0
    fields = ("pred", "truth", "lower", "upper", "episode")
    bar = tqdm(total=(clips + adapt_first * adapt_clips) * len(dirs), desc="evaluate-critic", unit="clip",
               dynamic_ncols=True)
    for directory in dirs:
        manifest = read_json(Path(directory) / "manifest.json")
        n_episodes = int(manifest["episodes"])
        counts = clip_allocation(n_episodes, clips, seed)
        cfg = clip_config(card, seed, frames=getattr(model, "reads_frames", True))
        name = Path(directory).name
        if name in per_world:
            raise ValueError(f"{directory}: a second world named {name!r} in one split (its results would mix with "
                             f"{per_world[name]['directory']}'s); give it its own split")
        store = per_world.setdefault(name, {"family": manifest["world"], "directory": directory,
                                            **{role: {k: [] for k in fields} for role in ("test", "adapt")}})
        pending: list[tuple[str, int, dict[str, Any]]] = []

        def flush(pending=pending, store=store, name=name) -> None:  # this world's, bound where it is defined
            nonlocal seconds, batches
            batch = collate_clips([item for *_, item in pending])
            start = time.perf_counter()
            last = clip_estimates(model, batch)
            seconds += time.perf_counter() - start
            batches += 1
            for (role, index, _), p, lo, hi, y in zip(pending, last["value"].tolist(), last["lower"].tolist(),
                                                      last["upper"].tolist(), batch["mc_return"].tolist()):
                for key, value in zip(fields, (p, y, lo, hi, index)):
                    store[role][key].append(value)
            bar.update(len(pending))
            bar.set_postfix(world=name)
            pending.clear()

        for _, episode in ClipDataset(directory, cfg, rank=0, world_size=1).episodes():
            index = episode_index(episode.meta)
            if not 0 <= index < n_episodes:
                raise ValueError(f"{directory}: episode {episode.meta['key']!r} has index {index}, outside the "
                                 f"manifest's {n_episodes} episodes")
            steps = episode.steps
            draw = random.Random(zlib.crc32(f"{seed}/{episode.meta['key']}".encode()))
            roles = [("test", sorted(draw.sample(range(steps), min(int(counts[index]), steps))))]
            if index < adapt_first:
                roles.append(("adapt", sorted(draw.sample(range(steps), min(adapt_clips, steps)))))
            for role, at in roles:
                for item in episode_clips(episode, cfg, at=at):
                    pending.append((role, index, item))
                    if len(pending) >= batch_size:
                        flush()
        if pending:
            flush()
        for role in ("test", "adapt"):
            store[role] = {k: np.asarray(v, dtype=int if k == "episode" else float) for k, v in store[role].items()}
    bar.close()
    tested = sum(len(w["test"]["pred"]) + len(w["adapt"]["pred"]) for w in per_world.values())
    return {"worlds": per_world, "s_per_iteration": seconds / max(batches, 1), "s_per_clip": seconds / max(tested, 1)}


@torch.no_grad()
def predict_prompt_swap(model, card: dict[str, Any], dirs: list[str], clips: int, batch_size: int,
                        seed: int, paraphrases: dict[str, list[str]] | None = None
                        ) -> tuple[dict[str, dict[str, np.ndarray]], list[str]]:
    """The prompt-swap rows of each world in ``dirs`` whose episodes store decomposed rewards: every test
    clip (the main table's) under every prompt of its family and under an empty prompt, with its exact
    counterfactual return (``card["gamma"]``) under each constraint, and under each of ``paraphrases``'
    phrasings of the family's constraints (rows with ``phrasing`` >= 0). Returns ``(rows per world, the
    directories skipped for storing no decomposition)``; rows as :data:`marl_vlcm.prompt_swap.ROW_FIELDS`."""
    from marl_vlcm.data import ClipDataset, collate_clips, episode_clips
    from marl_vlcm.data.counterfactual import (
        constraint_family,
        discounted_returns_under,
        has_reward_terms,
        prompt_under,
        recorded_constraint,
    )
    from marl_vlcm.jobs.prompt_swap import CANONICAL, EMPTY, ROW_FIELDS, paraphrased

    constant = card.get("constant_prompt")  # a critic pretrained without language reads its constant text only
    worlds, skipped = {}, []
    for directory in dirs:
        n_episodes = int(json.loads((Path(directory) / "manifest.json").read_text())["episodes"])
        counts = clip_allocation(n_episodes, clips, seed)
        cfg = dataclasses.replace(clip_config(card, seed, frames=getattr(model, "reads_frames", True)),
                                  constant_prompt=None)  # the prompts are set below
        rows: dict[str, list] = {k: [] for k in ROW_FIELDS}
        pending: list[tuple[dict[str, Any], dict[str, Any]]] = []

        def flush(pending=pending, rows=rows) -> None:  # this world's, bound where it is defined
            values = clip_estimates(model, collate_clips([item for item, _ in pending]))["value"].tolist()
            for (_, row), value in zip(pending, values):
                for key in ROW_FIELDS:
                    rows[key].append(value if key == "value" else row[key])
            pending.clear()

        clip_id, decomposed = 0, True
        for _, episode in ClipDataset(directory, cfg, rank=0, world_size=1).episodes():
            if not has_reward_terms(episode):
                decomposed = False
                break
            index, true = episode_index(episode.meta), recorded_constraint(episode)
            family = constraint_family(episode)
            returns = {c: discounted_returns_under(episode, c, cfg.gamma) for c in family}
            for item in episode_clips(episode, cfg, at=held_out_anchors(episode, counts[index], seed)):
                t = int(item["anchor"])
                for constraint in (*family, EMPTY):
                    prompt = EMPTY if constraint == EMPTY else prompt_under(episode, constraint)
                    truth = float("nan") if constraint == EMPTY else float(returns[constraint][t])
                    phrasings = [(CANONICAL, prompt)] + [
                        (k, paraphrased(prompt, constraint, text))
                        for k, text in enumerate((paraphrases or {}).get(constraint, []))]
                    for k, text in phrasings:
                        pending.append(({**item, "prompt": text if constant is None else constant},
                                        {"clip": clip_id, "episode": index, "constraint": constraint,
                                         "true_constraint": true, "truth": truth, "phrasing": k}))
                        if len(pending) >= batch_size:
                            flush()
                clip_id += 1
        if pending:
            flush()
        if not decomposed or not rows["clip"]:
            skipped.append(directory)
            continue
        worlds[Path(directory).name] = {k: np.asarray(v) for k, v in rows.items()}
    return worlds, skipped


def adaptive_coverage(world: dict[str, Any], ks: list[int], coverage: float, *, resamples: int, confidence: float,
                      seed: int) -> list[dict[str, Any]]:
    """PICP and MPIW of one world's intervals after recalibrating its conformal margin on the calibration
    clips of its first ``k`` episodes, for each ``k`` (``0``: the ID margin), with episode-bootstrap CIs, on
    the test clips of its episodes from ``max(ks)`` on. The recalibration is split-conformal on the world's
    own clips: the interval widens (or narrows) by the conformal quantile of ``max(lower - y, y - upper)``."""
    from marl_vlcm.critics.vlcm.losses import conformal_margin
    from marl_vlcm.metrics import cluster_bootstrap

    test, adapt = world["test"], world["adapt"]
    held = test["episode"] >= max(ks)
    if not held.any():
        raise ValueError(f"adapt_episodes={ks} leaves no test episode "
                         f"(the world has {len(np.unique(test['episode']))})")
    lower, upper, truth, episodes = (test[k][held] for k in ("lower", "upper", "truth", "episode"))
    rows = []
    for k in ks:
        mine = adapt["episode"] < k
        shift = 0.0
        if k:
            if not mine.any():
                raise ValueError(f"adapt_episodes: no calibration clip in the first {k} episodes")
            shift = conformal_margin(*(torch.as_tensor(adapt[key][mine]) for key in ("lower", "upper", "truth")),
                                     coverage)
        lo, hi = lower - shift, upper + shift

        def figures(i: np.ndarray, lo=lo, hi=hi) -> dict[str, float]:
            return {"picp": float(np.mean((truth[i] >= lo[i]) & (truth[i] <= hi[i]))),
                    "mpiw": float(np.mean(hi[i] - lo[i]))}

        ci = cluster_bootstrap(figures, episodes, resamples=resamples, confidence=confidence, seed=seed)
        rows.append({"k": k, "calibration_clips": int(mine.sum()) if k else 0, "margin_shift": float(shift),
                     **figures(np.arange(len(truth))), "ci": {m: list(v) for m, v in ci.items()},
                     "clips": int(len(truth)), "episodes": int(len(np.unique(episodes)))})
    return rows


def validate(cfg: EvaluateCriticConfig) -> None:
    """Fail before any work (and before the CLI writes ``config.yaml``) on a count or seed out of range, a
    dataset that does not exist, or a checkpoint that cannot be evaluated: not a pretrained critic's, one of a
    critic not registered (or without a pretrained model), one that does not say how its clips are cut (a bare
    MA-VLCM ``save_pretrained`` folder), or one with NaN or infinite weights (its critic's
    ``check_pretrained``)."""
    from marl_vlcm.critics.checkpoint import checkpoint_critic
    from marl_vlcm.critics.registry import pretrained_class
    from marl_vlcm.data import dataset_dirs
    from marl_vlcm.validation import check_positive, check_seed

    check_positive("batch_size", cfg.batch_size, "int")
    check_seed("seed", cfg.seed)
    if Path(cfg.checkpoint).is_dir():  # a hub id: checked in run, once loaded
        critic = pretrained_class(checkpoint_critic(cfg.checkpoint))
        critic.check_pretrained(cfg.checkpoint)
        if cfg.backbone and critic.critic_name != "vlcm":
            raise ValueError(f"backbone={cfg.backbone} is invalid with checkpoint={cfg.checkpoint}: a checkpoint of "
                             f"critic {critic.critic_name!r}, which has no backbone (an MA-VLCM's setting)")
    splits = given_splits(cfg)
    if not splits:
        raise ValueError(f"splits={dict(cfg.splits)} is invalid: expected at least one split with a dataset "
                         "directory, e.g. {id: [DIR]} (a split given [] is left out)")
    defaults = EvaluateCriticConfig.__dataclass_fields__["splits"].default_factory()
    for split, dirs in splits.items():
        if dirs == defaults.get(split) and not any(Path(d).exists() for d in dirs):
            raise FileNotFoundError(f"splits.{split}={dirs} does not exist: splits.{split} is the default (a "
                                    f"splits={{...}} override merges with the default splits); give "
                                    f"splits.{split}=[DIR, ...], or splits.{split}=[] to leave the split out")
        dataset_dirs(dirs)


def given_splits(cfg: EvaluateCriticConfig) -> dict[str, list[str]]:
    """The splits to evaluate: ``cfg.splits`` less those given no directory (``splits.ood=[]``)."""
    return {split: list(dirs) for split, dirs in cfg.splits.items() if dirs}


def constraint_kinds() -> dict[str, str]:
    """The kind of each task constraint (``keep_out_north`` -> ``keep_out``), for the per-kind figures."""
    from marl_vlcm.envs.offroad.constraints import CONSTRAINTS

    return {name: c.kind for name, c in CONSTRAINTS.items()}


def too_small_for_adaptation(sources: dict[str, list[str]], ks: list[int]) -> tuple[list[str], set[str]]:
    """``(warnings, directories)``: the worlds too small for the adaptation table (none of their episodes
    left to test after the first ``max(ks)``), which get none (said so, and printed); the rest do."""
    warnings, too_small = [], set()
    for directory in (d for dirs in sources.values() for d in dirs):
        episodes = read_json(Path(directory) / "manifest.json")["episodes"]
        if ks and episodes <= ks[-1]:
            too_small.add(directory)
            warnings.append(f"{directory}: {episodes} episodes leave none to test after the first {ks[-1]}: "
                            f"no adaptive coverage (collect more episodes, or lower adapt_episodes)")
    for warning in warnings:
        print(f"warning: {warning}")
    return warnings, too_small


def write_outputs(out: Path, results: dict[str, Any], rows: list[tuple], swap_rows: list[tuple],
                  scatter: dict[str, tuple[np.ndarray, np.ndarray]]) -> str:
    """``evaluation.json``, ``predictions.csv`` (one row per test clip), ``prompt_swap.csv`` (one row per test
    clip and prompt, with a prompt swap), ``table.md`` and ``values.png`` in ``out``; returns the table."""
    from marl_vlcm.plots import plot_value_scatter

    out.mkdir(parents=True, exist_ok=True)
    with atomic_path(out / "evaluation.json") as tmp:
        tmp.write_text(json.dumps(results, indent=1))
    with atomic_path(out / "predictions.csv") as tmp:  # for analyses beyond the table
        tmp.write_text("split,world,truth,pred,lower,upper,episode\n"
                       + "".join(f"{s},{w},{t:.6g},{p:.6g},{lo:.6g},{hi:.6g},{int(e)}\n"
                                 for s, w, t, p, lo, hi, e in rows))
    if swap_rows:
        fields = ("clip", "episode", "constraint", "true_constraint", "value", "truth", "phrasing")
        with atomic_path(out / "prompt_swap.csv") as tmp:
            tmp.write_text("split,world,clip,episode,constraint,true_constraint,value,truth,phrasing\n" + "".join(
                f"{s},{w},{c},{e},{k or CSV_EMPTY},{t},{v:.6g},{y:.6g},{p}\n" for s, w, r in swap_rows
                for c, e, k, t, v, y, p in zip(*(r[f] for f in fields))))
    table = table_ii(results)
    if any("prompt_swap" in entry for entry in results["splits"].values()):
        table += "\n\n" + prompt_swap_table(results)
    with atomic_path(out / "table.md") as tmp:
        tmp.write_text(table + "\n")
    plot_value_scatter(scatter, out / "values.png")
    return table


def run(cfg: EvaluateCriticConfig) -> dict[str, Any]:
    from marl_vlcm.data import dataset_dirs
    from marl_vlcm.envs.info import world_family

    validate(cfg)
    sources = {split: dataset_dirs(dirs) for split, dirs in given_splits(cfg).items()}
    ks = sorted(cfg.adapt_episodes)
    warnings, too_small = too_small_for_adaptation(sources, ks)
    model = load_pretrained(cfg.checkpoint, cfg.backbone)
    card = {**model.card, **model.clip_settings()}  # how it was trained, and how its clips are cut
    coverage = float(card.get("coverage", 0.9))
    interval = model.interval  # a critic without one gives a value only (lower = upper): no PICP, no MPIW
    figures = (lambda m: m) if interval else without_interval
    boot = {"resamples": cfg.bootstrap_resamples, "confidence": cfg.confidence, "seed": cfg.seed}
    paraphrases = read_paraphrases(cfg.prompt_file) if cfg.prompt_file else None
    results: dict[str, Any] = {"checkpoint": cfg.checkpoint, "critic": model.critic_name, **model.describe(),
                               "convention": card["convention"],
                               "target": card.get("target"), "coverage": coverage, "interval": interval,
                               "bootstrap": {"unit": "episode", "resamples": cfg.bootstrap_resamples,
                                             "confidence": cfg.confidence, "seed": cfg.seed},
                               "adapt_episodes": ks, "warnings": warnings, "splits": {}}
    scatter, rows, swap_rows = {}, [], []
    columns = ("pred", "truth", "lower", "upper")
    for split, dirs in sources.items():
        predictions = predict(model, card, dirs, cfg.clips, cfg.batch_size, cfg.seed,
                              adapt_first=ks[-1] if ks else 0, adapt_clips=cfg.adapt_clips_per_episode)
        families: dict[str, dict[str, list]] = {}
        worlds, adaptive = {}, {}
        for name, store in predictions["worlds"].items():
            test = store["test"]
            rows += [(split, name, *values) for values in zip(*(test[k] for k in ("truth", "pred", "lower", "upper",
                                                                                    "episode")))]
            worlds[name] = figures(metrics_with_ci(*(test[k] for k in columns), test["episode"], **boot))
            if ks and store["directory"] not in too_small:
                adaptive[name] = adaptive_coverage(store, ks, coverage, **boot)
                if not interval:  # k = 0 keeps the critic's own interval, which it has not
                    adaptive[name] = [without_interval(r) if r["k"] == 0 else r for r in adaptive[name]]
            fam = families.setdefault(world_family(store["family"]), {k: [] for k in (*columns, "cluster")})
            for k in columns:
                fam[k] += test[k].tolist()
            fam["cluster"] += [f"{name}/{e}" for e in test["episode"]]
        results["splits"][split] = {
            "s_per_iteration": predictions["s_per_iteration"], "s_per_clip": predictions["s_per_clip"],
            "families": {f: figures(metrics_with_ci(*(np.asarray(v[k]) for k in columns), np.asarray(v["cluster"]),
                                                    **boot))
                         for f, v in families.items()},
            "worlds": worlds, "adaptive": adaptive}
        for f, v in families.items():
            scatter[f"{split} {f}"] = (np.asarray(v["truth"]), np.asarray(v["pred"]))
        if cfg.prompt_swap:
            swap_worlds, skipped = predict_prompt_swap(model, card, dirs, cfg.clips, cfg.batch_size, cfg.seed,
                                                       paraphrases)
            for directory in skipped:
                warning = f"{directory}: its episodes store no decomposed rewards: no prompt swap"
                print(f"warning: {warning}")
                warnings.append(warning)
            if swap_worlds:
                results["splits"][split]["prompt_swap"] = prompt_swap_results(swap_worlds, constraint_kinds(), **boot)
                if paraphrases:
                    results["splits"][split]["paraphrases"] = paraphrase_results(swap_worlds, paraphrases, **boot)
                swap_rows += [(split, name, rows) for name, rows in swap_worlds.items()]
    table = write_outputs(Path(cfg.run_dir), results, rows, swap_rows, scatter)
    # the checkpoint keeps its Table II (the MA-VLCM's model card), unless evaluated on another backbone
    if not cfg.backbone and Path(cfg.checkpoint).is_dir():
        try:
            model.record_evaluation(cfg.checkpoint, table)
        except OSError as error:  # e.g. a read-only folder
            print(f"model card of {cfg.checkpoint} not updated: {error}")
    print(table)
    return results


INTERVAL_METRICS = ("mpiw", "picp")


def without_interval(m: dict[str, Any]) -> dict[str, Any]:
    """A metrics dict of a critic with no interval: MPIW and PICP (and their CIs) ``NaN``, not the width 0 and
    the share of exact hits that ``lower = upper`` gives."""
    ci = {k: ([float("nan")] * 2 if k in INTERVAL_METRICS else v) for k, v in m.get("ci", {}).items()}
    return {**m, **{k: float("nan") for k in INTERVAL_METRICS if k in m}, "ci": ci}


def with_ci(m: dict[str, Any], key: str, sign: str = "", interval: bool = True) -> str:
    """``value [lo, hi]`` of one figure of a metrics dict (the value alone when there is no interval; ``n/a``
    for MPIW and PICP of a critic without an interval)."""
    from marl_vlcm.metrics import format_with_ci

    if not interval and key in INTERVAL_METRICS:
        return "n/a"
    return format_with_ci(m[key], m.get("ci", {}).get(key), f"{sign}.3f")


def table_title(results: dict[str, Any]) -> str:
    """The table's title: the critic's kind (``MA-VLCM <backbone>`` with its adapters for an MA-VLCM,
    ``mlp-observations`` for the MLP control), with ``no interval`` for a critic without one."""
    clips = f"{results['convention']} clips"
    kind = results.get("kind") or f"MA-VLCM {results.get('backbone')}"  # evaluations written before ``kind``
    adapters = results.get("adapters", results.get("mode"))
    details = f"adapters {adapters}, {clips}" if adapters is not None else clips
    if results.get("interval", True):
        return f"{kind} ({details})"
    return f"{kind} critic ({details}; no interval: PICP and MPIW n/a)"


def table_ii(results: dict[str, Any]) -> str:
    """The paper's Table II layout, one row per split and world family, then per world (where a family's
    figure comes from); each figure with its episode-bootstrap CI. Then coverage against the number of a
    world's episodes its margin was recalibrated on."""
    level = int(round(100 * results.get("bootstrap", {}).get("confidence", 0.95)))
    header = ["| split | {} | Spearman | MSE | MAE | bias | MPIW | PICP | clips | episodes | s/iteration |",
              "|---|---|---|---|---|---|---|---|---|---|---|"]
    interval = results.get("interval", True)
    lines = [f"{table_title(results)}; value [{level}% CI, bootstrap over episodes]", ""]
    for group in ("families", "worlds"):
        lines += [header[0].format("world" if group == "families" else "world (each)"), header[1]]
        for split, entry in results["splits"].items():
            for name, m in entry[group].items():
                cells = [with_ci(m, k, "+" if k == "bias" else "", interval) for k in METRICS]
                lines.append(f"| {split.upper()} | {name} | " + " | ".join(cells)
                             + f" | {m['clips']} | {m.get('episodes', '')} | {entry['s_per_iteration']:.3f} |")
        lines.append("")
    if any(entry.get("adaptive") for entry in results["splits"].values()):
        target = results.get("coverage", 0.9)
        lines += [f"Coverage after recalibrating a world's conformal margin on its first k episodes (target "
                  f"{target:.2f}; tested on its episodes from {max(results['adapt_episodes'])} on)", "",
                  "| split | world | k | calibration clips | margin shift | PICP | MPIW | clips | episodes |",
                  "|---|---|---|---|---|---|---|---|---|"]
        for split, entry in results["splits"].items():
            for name, table in entry.get("adaptive", {}).items():
                for r in table:
                    own = interval or r["k"] > 0  # k = 0: the critic's own interval
                    lines.append(f"| {split.upper()} | {name} | {r['k']} | {r['calibration_clips']} | "
                                 f"{r['margin_shift']:+.3f} | {with_ci(r, 'picp', interval=own)} | "
                                 f"{with_ci(r, 'mpiw', interval=own)} | "
                                 f"{r['clips']} | {r['episodes']} |")
        lines.append("")
    return "\n".join(lines[:-1])


def register_configs() -> None:
    """Store :class:`EvaluateCriticConfig` as Hydra's ``evaluate-critic`` config."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="evaluate-critic", node=EvaluateCriticConfig)
