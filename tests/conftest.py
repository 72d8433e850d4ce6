"""Fixtures shared by the test files: the tiny budgets every smoke run uses, and tiny datasets collected once
per test process."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import pytest

# a MAPPO run of two iterations on small networks (add env=, critic= and run_dir=)
TINY_TRAIN = ["total_frames=160", "frames_per_batch=80", "env.num_envs=4", "env.max_steps=10", "logger.wandb=false",
              "algorithm.epochs=1", "algorithm.minibatches=2", "actor.hidden=[16]", "critic.hidden=[16]",
              "eval.episodes=2"]
# the two ends of the level spectrum, the cheapest collection that still has returns to rank
TWO_LEVELS = "levels=[{name: random, kind: random}, {name: expert}]"


@pytest.fixture
def tiny_train() -> list[str]:
    """:data:`TINY_TRAIN` (a fresh list: a test may extend it)."""
    return list(TINY_TRAIN)


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory: pytest.TempPathFactory) -> Callable[..., Path]:
    """``tiny_dataset(env="offroad-2ag", *extra)``: a 4-episode collection of ``env`` (10-step episodes, a
    24-cell map for Offroad, random and expert levels, 2 episodes per shard), collected once per distinct
    arguments in this test process. Tests read it; one that changes a dataset copies it first."""
    from marl_vlcm import cli

    made: dict[tuple[str, ...], Path] = {}

    def collect(env: str = "offroad-2ag", *extra: str) -> Path:
        key = (env, *extra)
        if key not in made:
            out = tmp_path_factory.mktemp("tiny-data") / env
            world = ["+overrides.map_size=24"] if env.startswith("offroad") else []
            cli.main(["collect", f"env={env}", f"out_dir={out}", "episodes=4", "+overrides.max_steps=10", *world,
                      "episodes_per_shard=2", "pilot_episodes=0", TWO_LEVELS, *extra])
            made[key] = out
        return made[key]

    return collect
