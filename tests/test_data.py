"""The MA-VLCM dataset: collection (levels, shards, resume), ``check-data`` and the clip loader."""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tarfile
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch
from omegaconf import OmegaConf

from marl_vlcm import cli
from marl_vlcm.data import (
    ClipConfig,
    ClipDataset,
    DataError,
    Episode,
    clip_loader,
    collate_clips,
    dataset_dirs,
    discounted_returns,
    encode_png,
    episode_clips,
    split_shards,
)
from marl_vlcm.jobs import collect
from marl_vlcm.jobs.check_data import check_dataset

from conftest import TINY_SPLIT

TINY = ["episodes=6", "+overrides.max_steps=12", "episodes_per_shard=2", "pilot_episodes=1"]
LEVELS = ["levels=[{name: random, kind: random}, {name: expert}]"]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "offroad"
    cli.main(["collect", "env=offroad-2ag", f"out_dir={out}", *TINY, *LEVELS, "+overrides.map_size=24"])
    return out


def synthetic_episode(steps: int, n: int = 2, p: int = 3, terminated: bool = True, seed: int = 0) -> Episode:
    rng = np.random.default_rng(seed)
    ends = np.zeros(steps, bool)
    ends[-1] = True
    frames = [encode_png(np.full((8, 8, 3), t, np.uint8)) for t in range(steps)]
    meta = {"schema_version": 1, "steps": steps, "n_agents": n, "obs_dim": p, "resolution": 8, "level": 0,
            "action": {"kind": "discrete", "dim": 4}, "prompt": "test", "world": "synthetic", "key": f"s{seed}",
            "world_config": {"max_steps": steps + 5}}
    return Episode(meta=meta, obs=rng.normal(size=(steps, n, p)).astype(np.float32), mask=np.ones((n, p), bool),
                   actions=rng.integers(0, 4, (steps, n)), rewards=rng.normal(size=(n, steps)).astype(np.float32),
                   adjacency=np.ones((steps, n, n), np.uint8), terminated=ends & terminated,
                   truncated=ends & (not terminated), frames=frames)


@pytest.mark.parametrize("convention", ["forward", "causal"])
def test_clip_targets_match_direct_sums(convention: str) -> None:
    """Targets against a direct loop over the rewards, with the episode end inside clips."""
    episode = synthetic_episode(steps=11)
    gamma, horizon = 0.9, 4
    cfg = ClipConfig(horizon=horizon, convention=convention, gamma=gamma, bootstrap_horizon=3)
    r = episode.rewards.mean(0).astype(np.float64)
    clips = episode_clips(episode, cfg, at=range(11))
    for t, clip in enumerate(clips):
        direct_h = sum(gamma ** k * r[t + k] for k in range(horizon) if t + k < 11)
        direct_mc = sum(gamma ** k * r[t + k] for k in range(11 - t))
        assert clip["return_h"].item() == pytest.approx(direct_h, abs=1e-5)
        assert clip["mc_return"].item() == pytest.approx(direct_mc, abs=1e-5)
        assert bool(clip["terminal"]) == (t + horizon >= 11)
        start = t if convention == "forward" else max(0, t - horizon + 1)
        times = np.arange(start, start + horizon)
        valid = (times >= 0) & (times < 11)
        # the clip's value is read where its anchor sits (causal) or after the whole clip (forward)
        expected_index = (min(horizon, 11 - t) - 1) if convention == "forward" else t - start
        assert (int(clip["value_index"]) == expected_index
                and times[expected_index] == (t if convention == "causal" else times[valid][-1]))
        assert clip["valid"].tolist() == valid.tolist()
        assert clip["times"].tolist() == np.where(valid, times, -1).tolist()
        assert clip["time_left"].tolist() == np.where(valid, 16 - times, 0).tolist()  # max_steps = 11 + 5
        # frame t holds the value t in every pixel; padding is zero
        assert clip["frames"][:, 0, 0, 0].tolist() == np.where(valid, times, 0).tolist()
        assert torch.equal(clip["obs"][valid], torch.from_numpy(episode.obs[times[valid]]))
        assert not clip["obs"][~valid].any()
        expected_steps = [sum(gamma ** k * r[s + k] for k in range(11 - s)) if ok else 0.0
                          for s, ok in zip(times, valid)]
        np.testing.assert_allclose(clip["step_mc_return"].numpy(), expected_steps, atol=1e-5)
        # bootstrap: V = G_t^(H) + gamma^H (1 - rho) Vbar(tau_{t+H}); tau starts at t+H (forward) or is the
        # causal window ending at t+H
        boot = clip["bootstrap"]
        b_times = (np.arange(t + horizon, t + horizon + 3) if convention == "forward"
                   else np.arange(t + 1, t + horizon + 1))
        b_valid = (b_times < 11) & (t + horizon < 11)
        assert boot["valid"].tolist() == b_valid.tolist()
        assert torch.equal(boot["obs"][b_valid], torch.from_numpy(episode.obs[b_times[b_valid]]))
        assert not boot["obs"][~b_valid].any()


def test_discounted_returns() -> None:
    np.testing.assert_allclose(discounted_returns(np.array([1.0, 2.0, 3.0]), 0.5), [2.75, 3.5, 3.0, 0.0])


def test_collate_pads_agents_and_dims_across_worlds() -> None:
    cfg = ClipConfig(horizon=3, bootstrap=False)
    small = episode_clips(synthetic_episode(5, n=2, p=3), cfg, at=[0])[0]
    big = episode_clips(synthetic_episode(5, n=4, p=6, seed=1), cfg, at=[1])[0]
    batch = collate_clips([small, big])
    assert batch["obs"].shape == (2, 3, 4, 6) and batch["adjacency"].shape == (2, 3, 4, 4)
    assert batch["agent_mask"].tolist() == [[True, True, False, False], [True] * 4]
    assert batch["obs_mask"][0].sum() == 6 and batch["obs_mask"][1].all()
    assert not batch["obs"][0, :, 2:].any() and not batch["obs"][0, :, :, 3:].any()
    assert batch["prompt"] == ["test", "test"]


def test_collect_round_trip(dataset: Path) -> None:
    manifest = json.loads((dataset / "manifest.json").read_text())
    assert [s["samples"] for s in manifest["shards"]] == [2, 2, 2]
    assert [lv["episodes"] for lv in manifest["levels"]] == [3, 3]
    assert manifest["levels"][0]["mean"] < manifest["levels"][1]["mean"]
    assert (dataset / "return_spectrum.png").stat().st_size > 0
    report = check_dataset(dataset, decode_frames=True)
    assert report["samples"] == 6 and report["frames"] == manifest["frames"]
    cfg = ClipConfig(horizon=8, convention="causal", clips_per_episode=0, stride=4, shuffle_buffer=0, resolution=32)
    clips = list(ClipDataset(str(dataset), cfg))
    assert len(clips) == sum(-(-12 // 4) for _ in range(6))  # episodes run their 12 steps (no goal reached)
    clip = clips[0]
    assert clip["frames"].shape == (8, 3, 32, 32) and clip["frames"].dtype == torch.uint8
    assert clip["obs"].shape[1:] == (2, 13 + 4 + 25) and clip["actions"].shape == (8, 2, 2)
    assert "Jackal" in clip["prompt"] and clip["world"] == "offroad-2ag"


def test_collection_resumes_to_identical_files(dataset: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "resumed"
    calls = {"n": 0}
    original = collect.WorldCollector.shard

    def killed_after_two(self, index, bar):
        if calls["n"] == 2:
            raise KeyboardInterrupt
        calls["n"] += 1
        return original(self, index, bar)

    args = ["collect", "env=offroad-2ag", f"out_dir={out}", *TINY, *LEVELS, "+overrides.map_size=24"]
    monkeypatch.setattr(collect.WorldCollector, "shard", killed_after_two)
    with pytest.raises(KeyboardInterrupt):
        cli.main(args)
    assert not (out / "manifest.json").exists() and (out / "shard-00001.tar").exists()
    monkeypatch.setattr(collect.WorldCollector, "shard", original)
    cli.main(args)
    for name in ("shard-00000.tar", "shard-00001.tar", "shard-00002.tar"):
        assert digest(out / name) == digest(dataset / name), name
    resumed = json.loads((out / "manifest.json").read_text())
    reference = json.loads((dataset / "manifest.json").read_text())
    assert resumed["shards"] == reference["shards"] and resumed["prompt"] == reference["prompt"]
    finished = digest(out / "manifest.json")
    cli.main(args)  # a rerun of the finished collection reuses every shard and rewrites the manifest unchanged
    assert digest(out / "manifest.json") == finished
    with pytest.raises(ValueError, match="another config"):
        run_collect(out, seed=1)


def run_collect(out: Path, **overrides) -> dict:
    """``collect`` called directly (Hydra would turn its errors into exit codes)."""
    settings = {"env": "offroad-2ag", "out_dir": str(out), "episodes": 6, "episodes_per_shard": 2, "pilot_episodes": 1,
                "overrides": {"max_steps": 12, "map_size": 24},
                "levels": [{"name": "random", "kind": "random"}, {"name": "expert"}], **overrides}
    cfg = OmegaConf.merge(OmegaConf.structured(collect.CollectConfig), settings)
    return collect.run(OmegaConf.to_object(cfg))


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_one_wide_level_does_not_collapse_the_others() -> None:
    """A random level's wide pilot spread (keep_out_north on terrain 0) leaves the levels separated."""
    pilot = {"random": (-73.51, 49.2), "epsilon-0.7": (-32.1, 18.95), "epsilon-0.3": (16.39, 2.94),
             "expert": (22.68, 0.71)}
    levels = [collect.LevelConfig(name=name) for name in pilot]
    stats = [{"mean": mean, "sem": sem} for mean, sem in pilot.values()]
    assert collect.check_levels(levels, stats, "offroad-3ag") == []
    tied = [{"mean": 1.0, "sem": 2.0}, {"mean": 4.0, "sem": 2.0}]  # 3 apart, 2 x 2.83 of noise
    with pytest.raises(ValueError, match="collapse to one return"):
        collect.check_levels(levels[:2], tied, "offroad-3ag")


def test_bad_level_lists_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="collapse to one return"):
        run_collect(tmp_path, env="rware-tiny-2ag", overrides={"max_steps": 12},
                    levels=[{"name": "a", "kind": "random"}, {"name": "b", "kind": "random"}])
    manifest = run_collect(tmp_path / "reordered", levels=[{"name": "expert"}, {"name": "random", "kind": "random"}],
                           pilot_episodes=2)["offroad-2ag"]
    assert [lv["name"] for lv in manifest["levels"]] == ["random", "expert"] and manifest["levels_ordered"]
    with pytest.raises(ValueError, match="kind='bad' is invalid; valid: random, expert, policy"):
        collect.LevelConfig(name="a", kind="bad")
    with pytest.raises(ValueError, match="unknown env 'nope'; collectable worlds: offroad-2ag"):
        run_collect(tmp_path, env="nope")
    assert not (tmp_path / "manifest.json").exists()  # the refusals wrote nothing


def corrupt(src: Path, dst: Path, mode: str) -> None:
    data = bytearray(src.read_bytes())
    if mode == "truncate":
        data = data[: len(data) // 2]
    else:  # flip bytes inside the second sample's arrays.npz
        with tarfile.open(src) as tar:
            member = [m for m in tar.getmembers() if m.name.endswith("arrays.npz")][1]
        for i in range(member.offset_data + 40, member.offset_data + 80):
            data[i] ^= 0xFF
    dst.write_bytes(bytes(data))


@pytest.mark.parametrize("mode", ["truncate", "flip"])
def test_bad_shards_name_shard_and_key(dataset: Path, tmp_path: Path, mode: str) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    for path in dataset.iterdir():
        (bad / path.name).write_bytes(path.read_bytes())
    corrupt(dataset / "shard-00001.tar", bad / "shard-00001.tar", mode)
    with pytest.raises(SystemExit, match="shard-00001.tar: sha256 mismatch"):
        cli.main(["check-data", str(bad)])
    cfg = ClipConfig(horizon=4, clips_per_episode=1, shuffle_buffer=0)
    with pytest.raises(DataError, match=r"shard-00001\.tar") as info:
        list(ClipDataset(str(bad), cfg))
    if mode == "flip":
        assert "offroad-2ag-L01-E000003" in str(info.value)
    skipping = ClipDataset(str(bad), ClipConfig(horizon=4, clips_per_episode=1, shuffle_buffer=0, on_error="skip"))
    clips = list(skipping)
    lost = sum(skipping.skipped.values())
    assert list(skipping.skipped) == [str(bad / "shard-00001.tar")]
    assert len(clips) + lost == 6 and lost >= 1


def test_ranks_and_workers_split_shards_without_duplicates(dataset: Path) -> None:
    assert sorted(sum((split_shards(list(range(7)), r, 2, w, 3) for r in range(2) for w in range(3)), [])) == \
        list(range(7))
    cfg = ClipConfig(horizon=4, clips_per_episode=2, frames=False, bootstrap=False)
    keys = []
    for rank in range(2):
        loader = clip_loader(str(dataset), cfg, batch_size=2, workers=2, rank=rank, world_size=2)
        keys += [(k, int(a)) for batch in loader for k, a in zip(batch["key"], batch["anchor"])]
    assert len(keys) == len(set(keys)) == 12  # 6 episodes x 2 clips, each once
    assert len({k for k, _ in keys}) == 6
    single = [(c["key"], int(c["anchor"])) for c in ClipDataset(str(dataset), cfg)]
    assert sorted(single) == sorted(keys)


def test_mappo_checkpoints_as_levels(tmp_path: Path) -> None:
    """Levels from MAPPO checkpoints at two stages of one run, beside the scripted ones."""
    run_dir = tmp_path / "train"
    cli.main(["train", "env=offroad-2ag", f"run_dir={run_dir}", "total_frames=80", "frames_per_batch=40",
              "env.num_envs=2", "env.max_steps=10", "logger.wandb=false", "algorithm.epochs=1",
              "algorithm.minibatches=1", "actor.hidden=[8]", "critic.hidden=[8]", "eval.episodes=0",
              "checkpoint_every=1", "keep_checkpoints=true"])
    stages = sorted((run_dir / "checkpoints").glob("frames_*.pt"))
    assert [p.name for p in stages] == ["frames_0000000040.pt", "frames_0000000080.pt"]
    levels = [{"name": f"mappo-{i}", "kind": "policy", "checkpoint": str(p)} for i, p in enumerate(stages)]
    out = tmp_path / "data"
    run_collect(out, pilot_episodes=0, episodes=4, levels=[{"name": "random", "kind": "random"}, *levels,
                                                         {"name": "expert"}])
    report = check_dataset(out)
    assert report["samples"] == 4 and list(report["levels"]) == ["random", "mappo-0", "mappo-1", "expert"]
    with pytest.raises(ValueError, match="trained on 'offroad-2ag', which does not fit"):
        run_collect(tmp_path / "other", env="offroad-3ag", pilot_episodes=0, levels=levels)


@pytest.mark.parametrize("split", ["id", "ood", "id-test", "ood-test"])
def test_split_presets_compose_to_valid_worlds(split: str) -> None:
    from hydra import compose, initialize_config_module

    from marl_vlcm.envs import make_config

    collect.register_configs()
    with initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3"):
        cfg = OmegaConf.to_object(compose("collect", overrides=[f"split={split}", "seed=3"]))
        # the test sets: the same worlds, 100 episodes each (20 per level); a command-line value still wins
        assert cfg.episodes == (100 if split.endswith("-test") else collect.CollectConfig.episodes)
        assert OmegaConf.to_object(compose("collect", overrides=[f"split={split}", "episodes=7"])).episodes == 7
        if split.endswith("-test"):
            base = OmegaConf.to_object(compose("collect", overrides=[f"split={split.removesuffix('-test')}"]))
            assert [(w.env, w.name, w.overrides) for w in cfg.worlds] == [(w.env, w.name, w.overrides)
                                                                          for w in base.worlds]
    assert cfg.out_dir == f"runs/data/{split}-seed3" and len(cfg.worlds) == 4
    for entry in cfg.worlds:
        make_config(entry.env, **entry.overrides)
    names = {entry.env for entry in cfg.worlds}
    if split == "ood":  # nothing the ID split trains on, except offroad-3ag on other terrain / prompts
        assert "rware-tiny-4ag" in names and "offroad-5ag" in names
        assert any(entry.overrides.get("constraint") == "avoid_rough" for entry in cfg.worlds)


def test_previous_actions_shift_by_one_step() -> None:
    """``actions=previous``: step t carries a_{t-1} (zero at the start), so V(s_t) never sees a_t."""
    episode = synthetic_episode(steps=6)
    current = episode_clips(episode, ClipConfig(horizon=3, convention="causal", bootstrap=False), at=[0, 4])
    previous = episode_clips(episode, ClipConfig(horizon=3, convention="causal", bootstrap=False, actions="previous"),
                             at=[0, 4])
    eye = np.eye(4, dtype=np.float32)
    assert torch.equal(current[1]["actions"][-1], torch.from_numpy(eye[episode.actions[4]]))
    assert torch.equal(previous[1]["actions"][-1], torch.from_numpy(eye[episode.actions[3]]))
    assert not previous[0]["actions"][0].any() and torch.equal(previous[0]["actions"][1],
                                                                torch.from_numpy(eye[episode.actions[0]]))


def test_loader_order_is_reproducible_with_workers(dataset: Path) -> None:
    """Two loaders with the same seed and epoch yield the same clips in the same order (exact resume)."""
    cfg = ClipConfig(horizon=4, clips_per_episode=2, frames=False, bootstrap=False, shuffle_buffer=4)
    runs = [[(k, int(a)) for b in clip_loader(str(dataset), cfg, batch_size=2, workers=2)
             for k, a in zip(b["key"], b["anchor"])] for _ in range(2)]
    assert runs[0] == runs[1] and len(runs[0]) == 12


def test_skipped_samples_reach_the_training_metrics(dataset: Path, tmp_path: Path) -> None:
    bad = tmp_path / "bad"
    bad.mkdir()
    for path in dataset.iterdir():
        (bad / path.name).write_bytes(path.read_bytes())
    corrupt(dataset / "shard-00001.tar", bad / "shard-00001.tar", "flip")
    run_dir = tmp_path / "run"
    cli.main(["pretrain", f"data.train=[{bad}]", f"run_dir={run_dir}", "data.clip.horizon=4", "data.clip.on_error=skip",
              "data.clip.shuffle_buffer=0", "data.clip.clips_per_episode=1", "data.workers=2", "batch_size=2",
              "micro_batch=2",
              "steps=6", "stats_clips=8",
              "model.gat_hidden=32", "model.gat_heads=2", "logger.wandb=false", "warmup_steps=1"])
    history = json.loads((run_dir / "summary.json").read_text())["history"]
    assert max(h["data/skipped_samples"] for h in history) >= 1


def test_pretrain_refuses_a_split_with_an_unfinished_world(tiny_dataset: Callable[..., Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture) -> None:
    """A split stopped during a later world (shards, no manifest) is not read as the worlds before it."""
    split = Path(shutil.copytree(tiny_dataset("offroad-2ag", *TINY_SPLIT), tmp_path / "split"))
    (split / "offroad-3ag" / "manifest.json").unlink()
    with pytest.raises(DataError, match=r"offroad-3ag.*unfinished"):
        dataset_dirs([str(split)])
    run_dir = tmp_path / "run"
    with pytest.raises(SystemExit) as info:
        cli.main(["pretrain", f"data.train=[{split}]", f"run_dir={run_dir}", "steps=1", "logger.wandb=false"])
    assert info.value.code != 0 and re.search(r"offroad-3ag.*unfinished", capsys.readouterr().err)
    assert not run_dir.exists() or not any(run_dir.iterdir())  # refused before the card or config were written


def test_family_weights_scale_clips_per_episode() -> None:
    episode = synthetic_episode(40)  # world "synthetic", family "synthetic"
    plain = episode_clips(episode, ClipConfig(horizon=4, clips_per_episode=5, bootstrap=False), anchor_seed=1)
    weighted = episode_clips(episode, ClipConfig(horizon=4, clips_per_episode=5, bootstrap=False,
                                                 family_weights={"synthetic": 2.0, "rware": 0.5}), anchor_seed=1)
    assert len(plain) == 5 and len(weighted) == 10
    assert len({int(c["anchor"]) for c in weighted}) == 10  # still without replacement
    with pytest.raises(ValueError, match="family_weights"):
        ClipConfig(family_weights={"rware": 0.0})


def test_episodes_without_a_time_limit_are_refused() -> None:
    from marl_vlcm.data import check_episode

    episode = synthetic_episode(5)
    check_episode(episode)
    del episode.meta["world_config"]
    with pytest.raises(ValueError, match="max_steps"):
        check_episode(episode)
