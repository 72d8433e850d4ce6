"""Episode seeds per block of worlds (:mod:`marl_vlcm.envs.seeding`): one env of ``K x n`` worlds seeded with
``K`` seeds is, block by block, the ``K`` envs of ``n`` worlds seeded with each, through resets at episode ends."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from marl_vlcm.envs.seeding import EpisodeSeeds
from marl_vlcm.envs.torchrl_env import make_train_env
from marl_vlcm.keys import ACTION, OBSERVATION

WORLDS = {"offroad-3ag": {"max_steps": 6}, "rware-tiny-2ag": {"max_steps": 6}}


def test_one_block_draws_what_one_generator_draws() -> None:
    mask = np.array([True, False, True, True])
    assert (EpisodeSeeds(4, 7).draw(mask) == np.random.default_rng(7).integers(2**31, size=3)).all()


@pytest.mark.parametrize("name", sorted(WORLDS))
def test_blocks_of_one_env_are_the_envs_of_their_seeds(name: str) -> None:
    seeds, n = [3, 11], 2
    stacked = make_train_env(name, len(seeds) * n, seed=seeds, **WORLDS[name])
    alone = [make_train_env(name, n, seed=s, **WORLDS[name]) for s in seeds]
    torch.manual_seed(0)
    td = stacked.rollout(14, break_when_any_done=False)  # two episode ends: resets draw new seeds per block
    for k, env in enumerate(alone):
        block = td[k * n:(k + 1) * n]
        steps, current = [], env.reset()
        for t in range(block.shape[1]):  # the block's actions, replayed in the env of its seed alone
            step, current = env.step_and_maybe_reset(current.set(ACTION, block[:, t][ACTION]))
            steps.append(step)
        out = torch.stack(steps, 1)
        for key in (OBSERVATION, ("next", "agents", "reward"), ("next", "done")):
            torch.testing.assert_close(out[key], block[key], rtol=0, atol=0)
        assert block["next", "done"].sum() >= 2 * n
    stacked.set_seed([5, 6], static_seed=True)
    assert [len(g.integers(10, size=1)) for g in stacked.base_env.episode_seeds.generators] == [1, 1]


def test_a_seed_list_that_does_not_divide_the_worlds_or_a_world_without_blocks_is_refused() -> None:
    with pytest.raises(ValueError, match=r"seed=\[1, 2, 3\] is invalid for 4 worlds"):
        make_train_env("offroad-3ag", 4, seed=[1, 2, 3])
    with pytest.raises(ValueError, match="needs a batched marl-vlcm world"):
        make_train_env("offroad-3ag", 4, seed=[1, 2], backend="reference")
