"""The language study: constraint splits, obeying and blind behaviour levels."""

from __future__ import annotations

import pytest
from omegaconf import OmegaConf

from marl_vlcm.envs.offroad.constraints import CONSTRAINT_NAMES
from marl_vlcm.jobs import collect

HELD_OUT = "keep_out_west"


def _compose(split: str):
    from hydra import compose, initialize_config_module

    collect.register_configs()
    with initialize_config_module(config_module="marl_vlcm.conf", version_base="1.3"):
        return OmegaConf.to_object(compose("collect", overrides=[f"split={split}", "seed=3"]))


@pytest.mark.parametrize("split", ["id-lang", "ood-lang", "heldout-lang"])
def test_language_splits(split: str) -> None:
    """id-lang: terrains 0 and 1 x every variant but the held-out one; ood-lang: terrain 7 x every variant;
    heldout-lang: the held-out variant; hint off everywhere; each expert level obeying and blind; the -test
    presets are the same worlds with 100 episodes each."""
    from marl_vlcm.envs import make_config

    cfg, test = _compose(split), _compose(f"{split}-test")
    worlds = {(w.overrides["terrain_seed"], w.overrides["constraint"]) for w in cfg.worlds}
    expected = {"id-lang": {(t, c) for t in (0, 1) for c in CONSTRAINT_NAMES if c != HELD_OUT},
                "ood-lang": {(7, c) for c in CONSTRAINT_NAMES},
                "heldout-lang": {(0, HELD_OUT), (1, HELD_OUT)}}[split]
    assert worlds == expected and len(cfg.worlds) == len(expected)
    assert all(w.overrides["planner_hint"] is False for w in cfg.worlds)
    for entry in cfg.worlds:
        make_config(entry.env, **entry.overrides)
    experts = [lv for lv in cfg.levels if lv.kind == "expert"]
    knobs = lambda lv: (lv.action_noise, lv.epsilon, lv.miss_goal_prob, lv.collision_prob)  # noqa: E731
    obeying = {knobs(lv) for lv in experts if lv.obey_constraint}
    blind = {knobs(lv) for lv in experts if not lv.obey_constraint}
    assert obeying == blind and len(obeying) == 4
    assert cfg.episodes == collect.CollectConfig.episodes and test.episodes == 100
    assert [(w.name, w.overrides) for w in test.worlds] == [(w.name, w.overrides) for w in cfg.worlds]
    assert test.out_dir == f"runs/data/{split}-test-seed3" and cfg.out_dir == f"runs/data/{split}-seed3"


def test_blind_levels_keep_the_stamps_of_older_collections() -> None:
    """A level that obeys (the default) fingerprints as before the knob existed; a blind one says so."""
    assert "obey_constraint" not in collect.level_fingerprint(collect.LevelConfig("expert"))
    assert collect.level_fingerprint(collect.LevelConfig("blind", obey_constraint=False))["obey_constraint"] is False
