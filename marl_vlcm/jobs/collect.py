"""``marl-vlcm collect env=<name> episodes=N out_dir=DIR``: the multi-level-optimality MA-VLCM dataset.

Episodes come from ``K`` policy levels (random, scripted experts with suboptimality knobs, MAPPO
checkpoints), listed worst to best. Episode ``i`` belongs to level ``i % K`` and is seeded with
``seed * 1_000_003 + i`` alone, so a shard's content depends on nothing but the config and its index:
a killed run restarted with the same arguments skips its finished shards (after checking their sha256)
and ends with the same files. Before collecting, ``pilot_episodes`` per level check that the levels do
not collapse to one return and order them worst to best; the order is saved in ``collect.json``, and a
restart reuses it instead of running the pilot again, so a level index means the same level in every
shard (whatever ``pilot_episodes`` the restart is given). ``worlds=[...]`` (the split presets under
``marl_vlcm/conf/split``) collects several worlds, each into ``out_dir/<name>``, after writing every world's
config to ``out_dir/split.json``, so that a reader sees which worlds are missing or unfinished
(:mod:`marl_vlcm.data.layout`). One dataset folder holds one collection: another split, a one-world collection
over a split or a split over a one-world dataset is refused, naming the differing keys; and one ``collect``
at a time: the job holds a lock on ``out_dir`` from before it writes anything (:func:`hold`).
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from omegaconf import MISSING
from tqdm import tqdm

from marl_vlcm.checkpoint import config_differences
from marl_vlcm.data import (
    SCHEMA_VERSION,
    DataError,
    Episode,
    check_episode,
    encode_episode,
    encode_png,
    sample_digest,
    sha256,
    write_shard,
)
from marl_vlcm.data.layout import SPLIT, collection_files, comparable, read_split, world_dirs
from marl_vlcm.envs import ExpertKnobs, make, make_expert, names
from marl_vlcm.io import atomic_path, read_json, remove_stale_temps

LEVEL_KINDS = ("random", "expert", "policy")
MANIFEST = "manifest.json"
FINGERPRINT = "collect.json"


@dataclass
class LevelConfig:
    """One policy level. ``kind``: ``random``, ``expert`` (the scripted expert with the knobs below) or
    ``policy`` (the actor of a ``marl-vlcm train`` checkpoint, sampled unless ``deterministic``).
    ``obey_constraint=false`` gives the expert blind to the world's task constraint (it plans as if there
    were none), so one world's data mix policies that obey and that ignore what the prompt asks."""

    name: str = MISSING
    kind: str = "expert"
    action_noise: float = 0.0
    epsilon: float = 0.0
    miss_goal_prob: float = 0.0
    collision_prob: float = 0.0
    checkpoint: str | None = None
    deterministic: bool = False
    obey_constraint: bool = True

    def __post_init__(self) -> None:
        if self.kind not in LEVEL_KINDS:
            raise ValueError(f"level {self.name!r}: kind={self.kind!r} is invalid; valid: {', '.join(LEVEL_KINDS)}")
        if (self.kind == "policy") != (self.checkpoint is not None):
            raise ValueError(f"level {self.name!r}: a checkpoint is required for kind=policy and only for it")


def default_levels() -> list[LevelConfig]:
    """Five levels from near-random to the zero-noise expert, ordered on RWARE and Offroad alike."""
    return [LevelConfig("random", "random"), LevelConfig("epsilon-0.7", epsilon=0.7),
            LevelConfig("miss-goal-0.5", miss_goal_prob=0.5), LevelConfig("epsilon-0.3", epsilon=0.3),
            LevelConfig("expert")]


@dataclass
class WorldEntry:
    """One world of a split: a registered name, its overrides and the sub-directory it goes to."""

    env: str = MISSING
    overrides: dict[str, Any] = field(default_factory=dict)
    name: str | None = None  # default: the env name
    episodes: int | None = None  # default: the job's ``episodes``


@dataclass
class CollectConfig:
    """Attributes:
        env: registered world to collect (ignored when ``worlds`` is set).
        overrides: world overrides (``max_steps``, ``terrain_seed``, ...).
        worlds: several worlds (a split); each goes to ``out_dir/<name>``.
        episodes: episodes per world, spread round robin over the levels.
        max_steps: episode length cap of every world (``None``: each world's own), for small datasets.
        levels: policy levels, worst to best.
        resolution: BEV frame side in pixels (64..384).
        episodes_per_shard: episodes per WebDataset tar shard.
        seed: dataset seed (episode seeds derive from it).
        pilot_episodes: episodes per level of the collapse check and ordering before collection (0: keep the
            given order).
        out_dir: dataset directory (shards, sidecars, ``manifest.json``, ``return_spectrum.png``).
    """

    env: str = "rware-tiny-2ag"
    overrides: dict[str, Any] = field(default_factory=dict)
    worlds: list[WorldEntry] = field(default_factory=list)
    episodes: int = 20
    max_steps: int | None = None
    levels: list[LevelConfig] = field(default_factory=default_levels)
    resolution: int = 64
    episodes_per_shard: int = 8
    seed: int = 0
    pilot_episodes: int = 2
    out_dir: str = "runs/data/${env}"
    run_dir: str = "${out_dir}"
    defaults: list[Any] = field(default_factory=lambda: ["_self_", {"split": None}])


class LevelPolicy:
    """A level as a team policy on a PettingZoo world: ``reset(seed)``, then ``act(obs)`` each step."""

    def __init__(self, level: LevelConfig, env) -> None:
        self.level, self.env = level, env
        self.actor = None
        if level.kind == "policy":
            from marl_vlcm.jobs.actors import load_actor

            self.actor, env_cfg = load_actor(level.checkpoint)
            if env_cfg.name not in names() or make(env_cfg.name).n_agents != env.n_agents:
                raise ValueError(f"level {level.name!r}: checkpoint {level.checkpoint} was trained on "
                                 f"{env_cfg.name!r}, which does not fit this world")
        else:
            knobs = ExpertKnobs(epsilon=1.0) if level.kind == "random" else ExpertKnobs(
                level.action_noise, level.epsilon, level.miss_goal_prob, level.collision_prob,
                level.obey_constraint)
            self.expert = make_expert(env, knobs)

    def reset(self, seed: int) -> None:
        if self.actor is None:
            self.expert.reset(seed)
        else:
            torch.manual_seed(seed)

    @torch.no_grad()
    def act(self, obs: dict[str, np.ndarray]) -> dict[str, Any]:
        if self.actor is None:
            return self.expert.act()
        from tensordict import TensorDict
        from torchrl.envs.utils import ExplorationType, set_exploration_type

        from marl_vlcm.keys import ACTION, OBSERVATION

        agents = self.env.possible_agents
        td = TensorDict({OBSERVATION: torch.as_tensor(np.stack([obs[a] for a in agents]))})
        mode = ExplorationType.DETERMINISTIC if self.level.deterministic else ExplorationType.RANDOM
        with set_exploration_type(mode):
            actions = self.actor(td)[ACTION].numpy()
        return dict(zip(agents, actions))


def reward_terms(infos: dict[str, dict], agents: list[str]) -> list[list[float]] | None:
    """``[agent][term]`` of one step: the base reward (every component but the world's constraint's) then
    the term of every constraint the world computes (``infos[a]["constraint_terms"]``); ``None`` for a
    world without constraints."""
    if not all("constraint_terms" in infos.get(a, {}) for a in agents):
        return None
    return [[sum(v for k, v in infos[a]["reward_components"].items() if k != "constraint"),
             *infos[a]["constraint_terms"].values()] for a in agents]


def record_episode(env, policy: LevelPolicy, seed: int, frames: bool = True) -> Episode:
    """Run one seeded episode and record everything the dataset stores (``meta`` without level fields).

    In a world with task constraints (Offroad) the episode also stores each step's reward decomposed into
    the base term and every constraint's term (``reward_terms``, names in ``meta["reward_terms"]``) and the
    prompt the world would have under each constraint (``meta["prompts"]``), so its return under any prompt
    of its family is exact (:mod:`marl_vlcm.data.counterfactual`)."""
    obs, _ = env.reset(seed=seed)
    policy.reset(seed)
    agents = env.possible_agents
    space = env.action_space(agents[0])
    discrete = hasattr(space, "n")
    record: dict[str, list] = {name: [] for name in ("obs", "actions", "rewards", "adjacency", "terminated",
                                                      "truncated", "frames", "terms")}
    prompt = env.prompt
    while env.agents:
        record["obs"].append(np.stack([obs[a] for a in agents]).astype(np.float32))
        record["adjacency"].append(env.adjacency().astype(np.uint8))
        if frames:
            record["frames"].append(encode_png(env.render()))
        actions = policy.act(obs)
        obs, rewards, terminations, truncations, infos = env.step(actions)
        record["terms"].append(reward_terms(infos, agents))
        stacked = np.stack([np.asarray(actions[a]) for a in agents])
        record["actions"].append(stacked.astype(np.int64) if discrete else
                                 np.clip(stacked, space.low, space.high).astype(np.float32))
        record["rewards"].append([rewards[a] for a in agents])
        record["terminated"].append(any(terminations.values()))
        record["truncated"].append(any(truncations.values()) and not any(terminations.values()))
    steps, p = len(record["obs"]), record["obs"][0].shape[-1]
    meta = {"schema_version": SCHEMA_VERSION, "world_config": dataclasses.asdict(env.config), "prompt": prompt,
            "seed": seed, "n_agents": len(agents), "obs_dim": p, "steps": steps,
            "action": {"kind": "discrete", "dim": int(space.n)} if discrete else
            {"kind": "continuous", "dim": int(space.shape[-1])},
            "resolution": env.resolution, "frame_format": "png"}
    terms = None
    if all(step is not None for step in record["terms"]) and hasattr(env, "prompt_with"):
        names = list(infos[agents[0]]["constraint_terms"])  # the world's constraints, in its order
        terms = np.asarray(record["terms"], np.float32).transpose(1, 0, 2).copy()  # (n, T, 1 + constraints)
        meta["reward_terms"] = ["base", *names]
        meta["prompts"] = {name: env.prompt_with(name) for name in ("none", *names)}
    return Episode(meta=meta, obs=np.stack(record["obs"]), mask=np.ones((len(agents), p), bool),
                   actions=np.stack(record["actions"]), rewards=np.asarray(record["rewards"], np.float32).T.copy(),
                   adjacency=np.stack(record["adjacency"]), terminated=np.asarray(record["terminated"]),
                   truncated=np.asarray(record["truncated"]), frames=record["frames"], reward_terms=terms)


def level_stats(returns: list[float]) -> dict[str, float]:
    values = np.asarray(returns, float)
    return {"episodes": len(values), "mean": float(values.mean()), "std": float(values.std()),
            "min": float(values.min()), "max": float(values.max()),
            "sem": float(values.std(ddof=1) / np.sqrt(len(values))) if len(values) > 1 else 0.0}


def check_levels(levels: list[LevelConfig], stats: list[dict[str, float]], world: str) -> list[str]:
    """Raise when the levels collapse to one return: no two levels' means differ by more than twice the
    standard error of their difference (one wide level, such as a random policy's, does not hide the others'
    spread). Return warnings for levels out of order: a mean below the previous level's by more than the
    noise, two standard errors or a quarter of the spread of the level means, whichever is larger (a few
    pilot episodes give poor standard errors)."""
    means = [s["mean"] for s in stats]
    table = ", ".join(f"{lv.name}={s['mean']:.3f}±{s['sem']:.3f}" for lv, s in zip(levels, stats))
    separated = any(abs(a["mean"] - b["mean"]) > max(1e-6, 2 * np.hypot(a["sem"], b["sem"]))
                    for i, a in enumerate(stats) for b in stats[i + 1:])
    if len(levels) < 2 or not separated:
        raise ValueError(f"{world}: the levels collapse to one return ({table}); a critic dataset needs "
                         "levels from near-random to near-optimal: add better or worse levels")
    return [f"{world}: level {b.name!r} (mean {sb['mean']:.3f}) is below level {a.name!r} "
            f"(mean {sa['mean']:.3f}); list levels worst to best"
            for a, b, sa, sb in zip(levels, levels[1:], stats, stats[1:])
            if sb["mean"] < sa["mean"] - max(2 * (sa["sem"] + sb["sem"]), 0.25 * (max(means) - min(means)))]


def level_fingerprint(level: LevelConfig) -> dict[str, Any]:
    """A level's fields; ``obey_constraint`` only where it is false (its default keeps the stamps of
    collections made before the field existed valid)."""
    fields = dataclasses.asdict(level)
    if fields["obey_constraint"]:
        del fields["obey_constraint"]
    return fields


def fingerprint(cfg: CollectConfig, env_name: str, overrides: dict[str, Any], episodes: int,
                levels: list[LevelConfig]) -> dict[str, Any]:
    """What a collection's shards depend on (besides the pilot's level order, saved beside it)."""
    return {"schema_version": SCHEMA_VERSION, "env": env_name, "overrides": overrides, "episodes": episodes,
            "levels": [level_fingerprint(lv) for lv in levels], "resolution": cfg.resolution,
            "episodes_per_shard": cfg.episodes_per_shard, "seed": cfg.seed}


def check_stamp(stamp: Path, expected: dict[str, Any]) -> dict[str, Any] | None:
    """The saved ``collect.json`` of a directory (``None`` if none); a ``ValueError`` listing the differing
    keys when it was collected with another config. Levels compare as a set: the pilot may reorder them."""
    if not stamp.exists():
        return None
    saved = read_json(stamp)
    key = lambda levels: sorted(levels, key=lambda lv: lv["name"])  # noqa: E731
    a = {**{k: v for k, v in saved.items() if k != "level_order"}, "levels": key(saved.get("levels", []))}
    differences = config_differences(a, {**expected, "levels": key(expected["levels"])}, ())
    if differences:
        raise ValueError(f"{stamp.parent} holds a collection with another config ({stamp}): "
                         + "; ".join(differences) + "; use another out_dir or restart with the same arguments "
                         "to resume")
    return saved


class WorldCollector:
    """Collects one world into ``out_dir``: pilot check, shards with sidecars, manifest and plot."""

    def __init__(self, cfg: CollectConfig, env_name: str, overrides: dict[str, Any], episodes: int,
                 out_dir: Path) -> None:
        if env_name not in names():
            raise ValueError(f"unknown env {env_name!r}; collectable worlds: {', '.join(names())}")
        if episodes < len(cfg.levels):
            raise ValueError(f"episodes={episodes} is invalid: expected at least one per level ({len(cfg.levels)})")
        if cfg.episodes_per_shard < 1:
            raise ValueError(f"episodes_per_shard={cfg.episodes_per_shard} is invalid: expected >= 1")
        self.cfg, self.env_name, self.episodes, self.out_dir = cfg, env_name, episodes, out_dir
        if cfg.max_steps is not None:
            overrides = {**overrides, "max_steps": cfg.max_steps}
        self.env = make(env_name, **{**overrides, "resolution": cfg.resolution})
        # the world's prompt before any episode (each episode's own, with its goals, is in its sidecar): the
        # manifest must not depend on which episodes this sitting ran, so a rerun that reuses every shard
        # rewrites it byte for byte
        self.prompt = self.env.prompt
        self.overrides = overrides
        self.levels = list(cfg.levels)
        self.policies = [LevelPolicy(level, self.env) for level in self.levels]

    def fingerprint(self) -> dict[str, Any]:
        return fingerprint(self.cfg, self.env_name, self.overrides, self.episodes, self.levels)

    def episode_seed(self, index: int) -> int:
        return self.cfg.seed * 1_000_003 + index

    def pilot(self) -> None:
        """Quick per-level returns on seeds disjoint from the data's: raises on a collapsed level list, and
        orders the levels worst to best by them (a world with another penalty structure, e.g. Offroad's
        ``avoid_rough``, can rank the knobs differently), saying so when the order changes."""
        k = self.cfg.pilot_episodes
        if k == 0:
            return
        returns = [[record_episode(self.env, policy, seed=2**31 - 1 - (i * len(self.levels) + lv),
                                   frames=False).team_return() for i in range(k)]
                   for lv, policy in enumerate(self.policies)]
        stats = [level_stats(r) for r in returns]
        check_levels(self.levels, stats, self.env_name)
        order = sorted(range(len(stats)), key=lambda i: stats[i]["mean"])
        if order != list(range(len(order))):
            print(f"{self.env_name}: levels ordered worst to best by the pilot: "
                  + ", ".join(f"{self.levels[i].name} ({stats[i]['mean']:.2f})" for i in order))
            self.levels = [self.levels[i] for i in order]
            self.policies = [self.policies[i] for i in order]

    def run(self) -> dict[str, Any]:
        out = self.out_dir
        out.mkdir(parents=True, exist_ok=True)
        remove_stale_temps(out)  # temp shards and sidecars of a killed run
        stamp = out / FINGERPRINT
        saved = check_stamp(stamp, self.fingerprint())
        if saved is not None and "level_order" in saved:  # a restart: the level order of the first run
            by_name = {lv.name: i for i, lv in enumerate(self.levels)}
            order = [by_name[name] for name in saved["level_order"]]
            self.levels = [self.levels[i] for i in order]
            self.policies = [self.policies[i] for i in order]
        else:
            self.pilot()
        with atomic_path(stamp) as tmp:
            tmp.write_text(json.dumps({**fingerprint(self.cfg, self.env_name, self.overrides, self.episodes,
                                                     self.cfg.levels),
                                       "level_order": [lv.name for lv in self.levels]}, indent=1, sort_keys=True))
        n_shards = -(-self.episodes // self.cfg.episodes_per_shard)
        sidecars = []
        bar = tqdm(total=self.episodes, desc=f"collect {self.env_name}", unit="ep", dynamic_ncols=True)
        for shard in range(n_shards):
            sidecars.append(self.shard(shard, bar))
        bar.close()
        return self.finish(sidecars)

    def shard(self, index: int, bar: tqdm) -> dict[str, Any]:
        """Write (or, when already finished, reuse) shard ``index``; returns its sidecar."""
        name = f"shard-{index:05d}.tar"
        path, sidecar_path = self.out_dir / name, self.out_dir / f"shard-{index:05d}.json"
        first = index * self.cfg.episodes_per_shard
        indices = range(first, min(self.episodes, first + self.cfg.episodes_per_shard))
        if path.exists() and sidecar_path.exists():
            sidecar = json.loads(sidecar_path.read_text())
            if sha256(str(path)) == sidecar["sha256"] and all(
                    r.get("level_name", self.levels[r["level"]].name) == self.levels[r["level"]].name
                    for r in sidecar["episodes"]):
                bar.update(len(indices))
                return sidecar
            print(f"{path}: does not match its sidecar (corrupted or mislabelled): collecting it again")
        samples, records = [], []
        for i in indices:
            lv = i % len(self.levels)
            start = time.perf_counter()
            episode = record_episode(self.env, self.policies[lv], self.episode_seed(i))
            key = f"{self.env_name}-L{lv:02d}-E{i:06d}"
            episode.meta.update(world=self.env_name, level=lv, level_name=self.levels[lv].name, episode=i)
            try:  # nothing that breaks the schema or holds NaN/inf is written as good data
                check_episode(episode)
            except ValueError as exc:
                raise ValueError(f"{self.env_name}: episode {i} (level {self.levels[lv].name!r}): {exc}") from exc
            samples.append(encode_episode(key, episode))
            records.append({"key": key, "level": lv, "level_name": self.levels[lv].name,
                            "return": episode.team_return(), "steps": episode.steps,
                            "seconds": time.perf_counter() - start,
                            "frame_bytes": sum(len(f) for f in episode.frames)})
            bar.update(1)
        with atomic_path(path) as tmp:
            write_shard(str(tmp), samples)
            sidecar = {"name": name, "samples": len(samples), "bytes": tmp.stat().st_size, "sha256": sha256(str(tmp)),
                       "sample_sha256": {s["__key__"]: sample_digest(s) for s in samples}, "episodes": records}
            with atomic_path(sidecar_path) as side_tmp:  # sidecar first: a shard without one is redone
                side_tmp.write_text(json.dumps(sidecar, indent=1))
        return sidecar

    def finish(self, sidecars: list[dict[str, Any]]) -> dict[str, Any]:
        records = [r for s in sidecars for r in s["episodes"]]
        for sidecar in sidecars:  # a level index must mean one level in every shard
            for r in sidecar["episodes"]:
                if r.get("level_name", self.levels[r["level"]].name) != self.levels[r["level"]].name:
                    raise DataError(f"shard {self.out_dir / sidecar['name']}: sample {r['key']!r} is level "
                                    f"{r['level_name']!r} but level index {r['level']} is "
                                    f"{self.levels[r['level']].name!r} here")
        per_level = []
        for lv, level in enumerate(self.levels):
            mine = [r for r in records if r["level"] == lv]
            steps, seconds = sum(r["steps"] for r in mine), sum(r["seconds"] for r in mine)
            per_level.append({"level": lv, "name": level.name, "kind": level.kind,
                              **level_stats([r["return"] for r in mine]),
                              "episodes_per_s": len(mine) / seconds, "steps_per_s": steps / seconds})
        warnings = check_levels(self.levels, per_level, self.env_name)
        for warning in warnings:
            print(f"warning: {warning}")
        frames = sum(r["steps"] for r in records)
        manifest = {
            "schema_version": SCHEMA_VERSION, "world": self.env_name, "prompt": self.prompt,
            "config": self.fingerprint(), "world_config": dataclasses.asdict(self.env.config),
            "shards": [{k: s[k] for k in ("name", "samples", "bytes", "sha256", "sample_sha256") if k in s}
                       for s in sidecars],
            "episodes": len(records), "frames": frames,
            "bytes_per_frame": sum(r["frame_bytes"] for r in records) / frames,
            "bytes_per_step_total": sum(s["bytes"] for s in sidecars) / frames,
            "levels": per_level, "levels_ordered": not any("below level" in w for w in warnings),
            "warnings": warnings,
        }
        with atomic_path(self.out_dir / MANIFEST) as tmp:
            tmp.write_text(json.dumps(manifest, indent=1))
        from marl_vlcm.plots import plot_return_spectrum

        plot_return_spectrum({self.env_name: ([lv.name for lv in self.levels], records)},
                             self.out_dir / "return_spectrum.png")
        print(f"{self.env_name}: {len(records)} episodes, {frames} frames, "
              f"{manifest['bytes_per_frame']:.0f} B/frame (PNG) -> {self.out_dir}")
        for s in per_level:
            print(f"  L{s['level']} {s['name']:<16} return {s['mean']:8.3f} ± {s['std']:.3f}  "
                  f"[{s['min']:.2f}, {s['max']:.2f}]  {s['episodes_per_s']:.2f} ep/s")
        return manifest


def _worlds(cfg: CollectConfig) -> list[tuple[str, str, dict[str, Any], int, Path]]:
    """``(name, env, overrides, episodes, out_dir)`` of every world the config collects."""
    entries = cfg.worlds or [WorldEntry(env=cfg.env, overrides=dict(cfg.overrides), name=None)]
    out = Path(cfg.out_dir)
    return [(entry.name or entry.env, entry.env, dict(entry.overrides), entry.episodes or cfg.episodes,
             out / (entry.name or entry.env) if cfg.worlds else out) for entry in entries]


def world_configs(cfg: CollectConfig) -> dict[str, dict[str, Any]]:
    """``{world name: fingerprint}`` of every world the config collects (its levels in the given order)."""
    configs = {}
    for name, env, overrides, episodes, _ in _worlds(cfg):
        if cfg.max_steps is not None:
            overrides = {**overrides, "max_steps": cfg.max_steps}
        configs[name] = fingerprint(cfg, env, overrides, episodes, list(cfg.levels))
    return configs


def check_out_dir(cfg: CollectConfig) -> None:
    """Raise a ``ValueError`` when ``out_dir`` holds another collection than this one, judged for the dataset
    as a whole (each world's ``collect.json`` is checked by :func:`check_stamp`): a split over a one-world
    dataset, a one-world collection over a split, or a split that leaves out a world ``split.json`` records
    (or, without one, a world folder there) or collects one of them with another config. A split that adds
    worlds to those recorded is accepted: the folder then holds that split, as its ``split.json`` says.
    The error names the differing keys."""
    out = Path(cfg.out_dir)
    record, worlds = read_split(out), [p.name for p in world_dirs(out)]
    hint = "use another out_dir, or the same arguments to resume it"
    if not cfg.worlds:
        if record is not None or worlds:
            held = sorted(record["worlds"]) if record is not None else worlds
            raise ValueError(f"out_dir={out} holds a split collection (worlds {', '.join(held)}); a one-world "
                             f"collection of {cfg.env} goes to a folder of its own: {hint}")
        return
    top = collection_files(out)
    if top:
        stamp = out / FINGERPRINT
        env = read_json(stamp).get("env", "?") if stamp.is_file() else "?"
        raise ValueError(f"out_dir={out} holds a one-world collection of {env} ({', '.join(top)}); a split "
                         f"(worlds=[...]) goes to a folder of its own: {hint}")
    expected = world_configs(cfg)
    if record is not None:
        saved, source = dict(record["worlds"]), out / SPLIT
    else:  # a split collected without split.json: its world folders must be worlds of this split
        saved = {name: read_json(out / name / FINGERPRINT) for name in worlds if (out / name / FINGERPRINT).is_file()}
        saved.update({name: None for name in worlds if name not in saved})
        source = out
    differences = []
    left_out = sorted(set(saved) - set(expected))
    if left_out:
        differences.append(f"worlds: {sorted(saved)} -> {sorted(expected)} ({', '.join(left_out)} not in this "
                           "collection)")
    common = sorted(name for name in set(saved) & set(expected) if saved[name] is not None)
    differences += config_differences({"worlds": {name: comparable(saved[name]) for name in common}},
                                      {"worlds": {name: comparable(expected[name]) for name in common}}, ())
    if differences:
        raise ValueError(f"out_dir={out} holds a collection with another config ({source}): "
                         + "; ".join(differences) + f"; {hint}")


def validate(cfg: CollectConfig) -> None:
    """Fail before any work (and before the CLI writes ``config.yaml``) on an unknown world, too few
    episodes, or an ``out_dir`` that holds a collection with another config (:func:`check_out_dir`)."""
    from marl_vlcm.envs.base import check_resolution
    from marl_vlcm.jobs.actors import read_train_checkpoint
    from marl_vlcm.validation import check_non_negative, check_positive, check_seed

    if cfg.episodes_per_shard < 1:
        raise ValueError(f"episodes_per_shard={cfg.episodes_per_shard} is invalid: expected >= 1")
    check_seed("seed", cfg.seed)
    check_non_negative("pilot_episodes", cfg.pilot_episodes)
    if cfg.max_steps is not None:
        check_positive("max_steps", cfg.max_steps, "int")
    check_resolution(cfg.resolution)
    level_names = [lv.name for lv in cfg.levels]
    if len(level_names) < 2:
        raise ValueError(f"levels {level_names} are invalid: a critic dataset needs at least two policy levels, "
                         "worst to best")
    if len(set(level_names)) != len(level_names):
        raise ValueError(f"levels {level_names} are invalid: level names must be distinct")
    for level in cfg.levels:
        if level.kind == "policy":
            read_train_checkpoint(level.checkpoint)
    for _, env, _, episodes, _ in _worlds(cfg):
        if env not in names():
            raise ValueError(f"unknown env {env!r}; collectable worlds: {', '.join(names())}")
        if episodes < len(cfg.levels):
            raise ValueError(f"episodes={episodes} is invalid: expected at least one per level ({len(cfg.levels)})")
    check_out_dir(cfg)  # the dataset as a whole, then each world's folder
    configs = world_configs(cfg)
    for name, *_, out in _worlds(cfg):
        check_stamp(out / FINGERPRINT, configs[name])


@contextlib.contextmanager
def hold(cfg: CollectConfig) -> Iterator[None]:
    """Hold ``out_dir`` (and ``run_dir``, where it differs) for this collection, from before anything is
    written (the CLI takes it before writing ``config.yaml``) to the end of :func:`run`: a second ``collect``
    into the same folder is refused while this one runs, naming its pid (:func:`marl_vlcm.run_dir.hold_run_dir`).
    The checks of :func:`validate` and the run-directory guard run again under the lock, so that a collection
    another process finished in the meantime is seen."""
    from marl_vlcm.run_dir import check_run_dir, hold_run_dir, holds

    folders = {Path(cfg.out_dir).resolve(): ("out_dir", cfg.out_dir)}
    folders.setdefault(Path(cfg.run_dir).resolve(), ("run_dir", cfg.run_dir))
    taken = not all(holds("collect", folder) for folder in folders)
    with contextlib.ExitStack() as stack:
        for _, (key, folder) in sorted(folders.items()):
            stack.enter_context(hold_run_dir("collect", folder, key=key))
        if taken:
            validate(cfg)
            for directory in {cfg.run_dir, *(out for *_, out in _worlds(cfg))}:  # no other job's outputs there
                check_run_dir("collect", directory)
        yield


def run(cfg: CollectConfig) -> dict[str, dict[str, Any]]:
    """Collect every world of the config (a split: after recording its worlds in ``split.json``); returns
    each world's manifest."""
    with hold(cfg):
        if cfg.worlds:
            with atomic_path(Path(cfg.out_dir) / SPLIT) as tmp:
                tmp.write_text(json.dumps({"schema_version": SCHEMA_VERSION, "worlds": world_configs(cfg)},
                                          indent=1, sort_keys=True))
        return {name: WorldCollector(cfg, env, overrides, episodes, out).run()
                for name, env, overrides, episodes, out in _worlds(cfg)}


def register_configs() -> None:
    """Store :class:`CollectConfig` as Hydra's ``collect`` config (splits: ``split=<name>``)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="collect", node=CollectConfig)
