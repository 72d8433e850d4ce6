"""The batched offroad TorchRL env: specs, partial resets, seeding and agreement with single worlds."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch
from torchrl.envs.utils import check_env_specs

from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.env import DISCRETE_ACTIONS, OffroadWorld
from marl_vlcm.envs.offroad.torchrl_env import OffroadTorchEnv
from marl_vlcm.envs.offroad.world import OffroadBatch

NUM_ENVS = 4


def make_env(action_type: str = "continuous", seed: int | None = 0, **kwargs) -> OffroadTorchEnv:
    return OffroadTorchEnv(OffroadConfig(max_steps=10, action_type=action_type), NUM_ENVS, seed=seed, **kwargs)


def test_specs_without_the_planner_hint() -> None:
    env = OffroadTorchEnv(OffroadConfig(max_steps=10, planner_hint=False), NUM_ENVS, seed=0)
    check_env_specs(env, seed=0)
    assert env.observation_spec["agents", "observation"].shape[-1] == OffroadBatch(OffroadConfig()).obs_dim - 3


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_specs_and_rollout_with_auto_resets(action_type: str) -> None:
    env = make_env(action_type)
    check_env_specs(env, seed=0)
    td = env.rollout(50, break_when_any_done=False)
    n = env.n_agents
    assert td.batch_size == (NUM_ENVS, 50)
    assert td["agents", "observation"].shape == (NUM_ENVS, 50, n, env.batch.obs_dim)
    assert td["next", "agents", "reward"].shape == (NUM_ENVS, 50, n, 1)
    assert td["next", "done"].shape == td["next", "episode_success"].shape == (NUM_ENVS, 50, 1)
    assert td["next", "done"].sum() >= 4 * NUM_ENVS  # several episodes of 10 steps per world
    elapsed = td["state"][..., -1]  # the elapsed fraction restarts at zero after every reset
    assert (elapsed[:, 10] == 0).all() and (elapsed[:, 11] > 0).all()
    rewards = td["next", "agents", "reward"]
    assert (rewards == rewards[..., :1, :]).all()  # the team reward is shared


def test_partial_reset_keeps_other_worlds() -> None:
    env = make_env()
    td = env.reset()
    for _ in range(3):
        td = env.step(td.set(("agents", "action"), env.action_spec.rand()["agents", "action"]))["next"].clone()
    before = td.clone()
    mask = torch.tensor([[True], [False], [True], [False]])
    after = env.reset(td.set("_reset", mask))
    assert np.array_equal(env.batch.t, [0, 3, 0, 3])
    assert torch.equal(after["state"][~mask[:, 0]], before["state"][~mask[:, 0]])
    assert not torch.equal(after["state"][mask[:, 0]], before["state"][mask[:, 0]])
    # the rollout's own partial resets keep the worlds out of step: 10-step episodes, 3 steps apart
    td = env.rollout(20, tensordict=after.exclude("_reset"), auto_reset=False, break_when_any_done=False)
    done_steps = [torch.nonzero(td["next", "done"][b, :, 0])[:, 0].tolist() for b in range(NUM_ENVS)]
    assert done_steps == [[9, 19], [6, 16], [9, 19], [6, 16]]


def test_batch_mask_reset_matches_full_reset() -> None:
    config = OffroadConfig(max_steps=10)
    batch, fresh = OffroadBatch(config, 3), OffroadBatch(config, 3)
    batch.reset(seed=0)
    batch.step(np.ones((3, config.n_agents, 2)))
    obs = batch.reset(seed=[5, 6, 7], mask=np.array([False, True, False]))
    assert np.array_equal(batch.t, [1, 0, 1])
    np.testing.assert_array_equal(obs[1], fresh.reset(seed=[5, 6, 7])[1])


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
def test_same_seed_same_rollout(action_type: str) -> None:
    rollouts = []
    for seed in (3, 3, 4):
        env = make_env(action_type, seed=None)
        env.set_seed(seed)
        torch.manual_seed(0)  # random actions come from torch's global generator
        rollouts.append(env.rollout(25, break_when_any_done=False))
    assert (rollouts[0] == rollouts[1]).all()
    assert not torch.equal(rollouts[0]["state"], rollouts[2]["state"])


@pytest.mark.parametrize("action_type", ["continuous", "discrete"])
@pytest.mark.parametrize("team_reward", [True, False])
def test_matches_single_worlds(action_type: str, team_reward: bool) -> None:
    env = make_env(action_type, team_reward=team_reward)
    td = env.reset()
    worlds = [OffroadWorld(env.config) for _ in range(NUM_ENVS)]
    for b, world in enumerate(worlds):
        obs, _ = world.reset(seed=int(env.world_seeds[b]))
        np.testing.assert_array_equal(td["agents", "observation"][b].numpy(), np.stack(list(obs.values())))
    torch.manual_seed(1)
    for _step in range(env.config.max_steps):
        td = env.step(td.set(("agents", "action"), env.action_spec.rand()["agents", "action"]))
        actions = td["agents", "action"].numpy()
        for b, world in enumerate(worlds):
            obs, rewards, terminated, truncated, infos = world.step(dict(zip(world.possible_agents, actions[b])))
            expected = [infos[a]["team_reward"] if team_reward else rewards[a] for a in world.possible_agents]
            np.testing.assert_allclose(td["next", "agents", "reward"][b, :, 0].numpy(), expected, rtol=1e-5,
                                       atol=1e-6)
            np.testing.assert_array_equal(td["next", "agents", "observation"][b].numpy(),
                                          np.stack(list(obs.values())))
            assert bool(td["next", "done"][b]) == (terminated["agent_0"] or truncated["agent_0"])
        td = td["next"].clone()
    assert td["done"].all()


def test_frames_match_single_worlds() -> None:
    """The batched renderer draws every world's frame (trails included, cleared at a reset of that world
    only) exactly as a single world's ``render`` does."""
    env = make_env(bev_resolution=64)
    td = env.reset()
    worlds = {b: OffroadWorld(replace(env.config, resolution=64)) for b in range(NUM_ENVS)}

    def run(td, steps: int):
        for _ in range(steps):
            td = env.step(td.set(("agents", "action"), env.action_spec.rand()["agents", "action"]))
            for b, world in worlds.items():
                world.step(dict(zip(world.possible_agents, td["agents", "action"][b].numpy())))
                np.testing.assert_array_equal(td["next", "frame"][b].numpy(), world.render())
            td = td["next"].clone()
        return td

    for b, world in worlds.items():
        world.reset(seed=int(env.world_seeds[b]))
        np.testing.assert_array_equal(td["frame"][b].numpy(), world.render())
    torch.manual_seed(1)
    td = run(td, env.config.max_steps)  # every world is done: reset worlds 0 and 2 only
    td = env.reset(td.set("_reset", torch.tensor([True, False, True, False])[:, None]))
    worlds = {b: worlds[b] for b in (0, 2)}
    for b, world in worlds.items():
        world.reset(seed=int(env.world_seeds[b]))
        np.testing.assert_array_equal(td["frame"][b].numpy(), world.render())
    run(td, 4)


def test_discrete_actions_map_to_commands() -> None:
    env = make_env("discrete")
    assert env.action_spec["agents", "action"].space.n == len(DISCRETE_ACTIONS)
    td = env.reset()
    still = torch.zeros(NUM_ENVS, env.n_agents, dtype=torch.int64)  # index 0: zero speed, full right turn
    env.step(td.set(("agents", "action"), still))
    assert np.allclose(env.batch.vel[..., 0], 0.0)
    np.testing.assert_allclose(env.batch.vel[..., 1], DISCRETE_ACTIONS[0, 1] * env.config.w_max)
