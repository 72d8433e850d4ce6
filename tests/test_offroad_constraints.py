"""Offroad task constraints: stated only in the prompt (nothing observed carries them), their reward terms,
the batched backend's agreement with single worlds, and the experts that obey or ignore them."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from marl_vlcm.envs import ExpertKnobs, make, make_expert
from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.constraints import (
    CONSTRAINT_NAMES,
    CONSTRAINTS,
    KEEP_OUT_PENALTY,
    STAY_CLOSE_M,
    STAY_CLOSE_PENALTY,
    TERM_NAMES,
    constraint_terms,
    keep_out_mask,
)
from marl_vlcm.envs.offroad.env import OffroadWorld
from marl_vlcm.envs.offroad.torchrl_env import OffroadTorchEnv
from marl_vlcm.envs.offroad.world import BASE_COMPONENTS, OffroadBatch

SEEDS, STEPS = 6, 40


def _rollout(constraint: str, planner_hint: bool) -> dict[str, np.ndarray]:
    """Random-action rollouts of ``SEEDS`` batched worlds: observations, states, frames, rewards, terms."""
    config = OffroadConfig(constraint=constraint, planner_hint=planner_hint, max_steps=STEPS)
    batch = OffroadBatch(config, SEEDS)
    actions = np.random.default_rng(0).uniform(-1, 1, (STEPS, SEEDS, config.n_agents, 2))
    out = {"obs": [batch.reset(seed=10)], "state": [batch.state()], "rewards": [], "constraint": [],
           "terms": {name: [] for name in TERM_NAMES}}
    for t in range(STEPS):
        obs, rewards, _, _, components = batch.step(actions[t])
        out["obs"].append(obs)
        out["state"].append(batch.state())
        out["rewards"].append(rewards)
        out["constraint"].append(components["constraint"])
        for name in TERM_NAMES:
            out["terms"][name].append(batch.constraint_terms[name])
    return {"obs": np.stack(out["obs"]), "state": np.stack(out["state"]), "rewards": np.stack(out["rewards"]),
            "constraint": np.stack(out["constraint"]),
            "terms": {k: np.stack(v) for k, v in out["terms"].items()}}


@pytest.mark.parametrize("planner_hint", [False, True])
def test_nothing_observed_carries_the_constraint(planner_hint: bool) -> None:
    """Observations (planner hint included: it is planned on the unconstrained map) and states are the same
    under every constraint; only the reward moves, by exactly the constraint's term, and it does move."""
    free = _rollout("none", planner_hint)
    assert not free["constraint"].any()
    for name in TERM_NAMES:
        bound = _rollout(name, planner_hint)
        np.testing.assert_array_equal(bound["obs"], free["obs"])
        np.testing.assert_array_equal(bound["state"], free["state"])
        for other in TERM_NAMES:  # every term is computed whatever the world's constraint
            np.testing.assert_array_equal(bound["terms"][other], free["terms"][other])
        np.testing.assert_allclose(bound["rewards"] - free["rewards"], bound["terms"][name], atol=1e-12)
        np.testing.assert_array_equal(bound["constraint"], bound["terms"][name])
        assert (bound["rewards"] < free["rewards"] - 1e-9).any(), f"{name} never bites"


def test_frames_do_not_carry_the_constraint() -> None:
    frames = []
    for name in CONSTRAINT_NAMES:
        env = make("offroad-3ag", constraint=name, resolution=64)
        env.reset(seed=3)
        env.step({a: np.array([1.0, 0.2]) for a in env.agents})
        frames.append(env.render())
    assert all(np.array_equal(frames[0], f) for f in frames[1:])


def test_reward_terms_by_hand() -> None:
    """Keep-out halves, the stay-close range and the rough-ground multiplier; parked robots pay nothing."""
    extent, dt = 32.0, 0.2
    pos = np.array([[[4.0, 30.0], [6.0, 30.0], [28.0, 2.0]]])  # two robots together in the north-west
    trav = np.array([[1.0, 0.5, 0.0]])
    active = np.array([[True, True, True]])
    terms = constraint_terms(pos, trav, active, 1.0, dt, extent)
    np.testing.assert_allclose(terms["keep_out_north"], [[-KEEP_OUT_PENALTY * dt] * 2 + [0.0]])
    np.testing.assert_allclose(terms["keep_out_south"], [[0.0, 0.0, -KEEP_OUT_PENALTY * dt]])
    np.testing.assert_allclose(terms["keep_out_west"], [[-KEEP_OUT_PENALTY * dt] * 2 + [0.0]])
    np.testing.assert_allclose(terms["keep_out_east"], [[0.0, 0.0, -KEEP_OUT_PENALTY * dt]])
    np.testing.assert_allclose(terms["stay_close"], [[0.0, 0.0, -STAY_CLOSE_PENALTY * dt]])
    np.testing.assert_allclose(terms["avoid_rough"], [[0.0, -4.0 * 0.5 * dt, -4.0 * dt]])
    parked = constraint_terms(pos, trav, np.array([[True, True, False]]), 1.0, dt, extent)
    assert parked["stay_close"][0, 2] == 0 and parked["keep_out_south"][0, 2] == 0
    assert keep_out_mask(np.array([16.0, 16.0]), "north", extent) and not keep_out_mask(
        np.array([16.0, 16.0]), "south", extent)
    near = np.array([[[0.0, 0.0], [STAY_CLOSE_M - 0.1, 0.0]]])
    assert not constraint_terms(near, np.ones((1, 2)), np.ones((1, 2), bool), 1.0, dt, extent)["stay_close"].any()


def test_avoid_rough_reward_is_the_five_fold_traversability_cost() -> None:
    """The split into a base traversability term and the constraint's term keeps the 5x-weighted reward."""
    env = make("offroad-3ag", constraint="avoid_rough")
    env.reset(seed=0)
    for _ in range(20):
        _, rewards, _, _, infos = env.step({a: np.array([1.0, 0.3]) for a in env.agents})
        for agent, info in infos.items():
            parts = info["reward_components"]
            assert parts["constraint"] == pytest.approx(4.0 * parts["traversability"], abs=1e-12)
            assert rewards[agent] == pytest.approx(sum(parts.values()), abs=1e-12)


def test_prompts_of_a_family_differ_only_in_the_constraint_clause() -> None:
    prompts = {}
    for name in CONSTRAINT_NAMES:
        env = make("offroad-3ag", constraint=name)
        env.reset(seed=2)
        prompts[name] = env.prompt
        assert CONSTRAINTS[name].clause in env.prompt
    assert len(set(prompts.values())) == len(CONSTRAINT_NAMES)
    free = prompts["none"]
    head = free.split(" staying on")[0]
    for prompt in prompts.values():
        assert prompt.startswith(head) and prompt.endswith(free[free.index(" Goals:"):])
    words = {name: set(prompts[name].split()) for name in CONSTRAINT_NAMES if name.startswith("keep_out")}
    for a in words:
        for b in words:
            if a != b:
                assert len(words[a] ^ words[b]) == 2  # "northern" vs "southern", ...


def test_prompt_with_gives_the_other_worlds_prompts() -> None:
    env = make("offroad-3ag", constraint="keep_out_east")
    env.reset(seed=4)
    for name in CONSTRAINT_NAMES:
        other = make("offroad-3ag", constraint=name)
        other.reset(seed=4)
        assert env.prompt_with(name) == other.prompt


def test_stay_close_needs_two_robots() -> None:
    with pytest.raises(ValueError, match="stay_close"):
        OffroadConfig(n_agents=1, constraint="stay_close")
    with pytest.raises(ValueError, match="obey_constraint"):
        ExpertKnobs(obey_constraint="yes")


@pytest.mark.parametrize("constraint", ["keep_out_north", "stay_close"])
def test_torchrl_env_matches_single_worlds_under_a_constraint(constraint: str) -> None:
    config = OffroadConfig(max_steps=12, constraint=constraint)
    env = OffroadTorchEnv(config, 4, seed=0, team_reward=False)
    td = env.reset()
    worlds = [OffroadWorld(config) for _ in range(4)]
    for b, world in enumerate(worlds):
        world.reset(seed=int(env.world_seeds[b]))
    torch.manual_seed(1)
    for _ in range(config.max_steps):
        td = env.step(td.set(("agents", "action"), env.action_spec.rand()["agents", "action"]))
        actions = td["agents", "action"].numpy()
        for b, world in enumerate(worlds):
            obs, rewards, *_ = world.step(dict(zip(world.possible_agents, actions[b])))
            np.testing.assert_allclose(td["next", "agents", "reward"][b, :, 0].numpy(), list(rewards.values()),
                                       rtol=1e-5, atol=1e-6)
            np.testing.assert_array_equal(td["next", "agents", "observation"][b].numpy(),
                                          np.stack(list(obs.values())))
        td = td["next"].clone()


def _episode(constraint: str, obey: bool, seed: int, knobs: dict | None = None) -> dict[str, np.ndarray]:
    """One expert episode: positions, base return and every constraint's return (team means)."""
    env = make("offroad-3ag", constraint=constraint)
    expert = make_expert(env, ExpertKnobs(obey_constraint=obey, **(knobs or {})), seed=seed)
    env.reset(seed=seed)
    expert.reset(seed=seed)
    positions, base, terms = [env.batch.pos[0].copy()], 0.0, dict.fromkeys(TERM_NAMES, 0.0)
    while env.agents:
        _, _, _, _, infos = env.step(expert.act())
        positions.append(env.batch.pos[0].copy())
        for info in infos.values():
            base += sum(info["reward_components"][k] for k in BASE_COMPONENTS) / env.n_agents
            for name in TERM_NAMES:
                terms[name] += info["constraint_terms"][name] / env.n_agents
    return {"positions": np.stack(positions), "base": base, **terms}


@pytest.mark.parametrize("constraint", TERM_NAMES)
def test_blind_expert_drives_as_without_the_constraint(constraint: str) -> None:
    blind = _episode(constraint, obey=False, seed=1, knobs={"epsilon": 0.3})
    free = _episode("none", obey=True, seed=1, knobs={"epsilon": 0.3})
    np.testing.assert_array_equal(blind["positions"], free["positions"])


@pytest.mark.parametrize("constraint", ["avoid_rough", "keep_out_west"])
def test_obeying_expert_pays_less_for_its_constraint(constraint: str) -> None:
    """Planning on the constrained cost lowers the constraint's penalty over a few seeded episodes."""
    obey = [_episode(constraint, True, seed)[constraint] for seed in range(3)]
    blind = [_episode(constraint, False, seed)[constraint] for seed in range(3)]
    assert np.mean(obey) > np.mean(blind)
