"""RWARE world: rewards and truncation, state/adjacency/render/prompt contracts, overrides, expert."""

from __future__ import annotations

import re

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test

from marl_vlcm.envs import ExpertKnobs, make, make_expert
from marl_vlcm.envs.rware.render import REQUESTED

LAYOUT = "x.x/x.x/.../.g."


def run_episode(env, policy, seed: int) -> tuple[float, int]:
    """Team return (sum over agents) and number of steps of one episode."""
    env.reset(seed=seed)
    total, steps = 0.0, 0
    while env.agents:
        _, rewards, _, _, _ = env.step(policy())
        total, steps = total + sum(rewards.values()), steps + 1
    return total, steps


def test_parallel_api():
    parallel_api_test(make("rware-tiny-2ag", max_steps=60), num_cycles=200)


def test_truncation_and_reward_mapping():
    env = make("rware-tiny-2ag", max_steps=5)
    env.reset(seed=0)
    for t in range(5):
        obs, rewards, terms, truncs, infos = env.step({a: 1 for a in env.agents})
        assert all(o.dtype == np.float32 and o.shape == env.observation_spaces[a].shape for a, o in obs.items())
        assert not any(terms.values()) and all(truncs.values()) == (t == 4)
        assert all(infos[a]["reward_components"] == {"delivery": r} for a, r in rewards.items())
    assert env.agents == []


def test_delivery_reward_goes_to_the_delivering_agent():
    env = make("rware-tiny-2ag-hard", layout="xxx/g..")
    env.reset(seed=0)
    wh = env.warehouse
    down = type(wh.agents[0].dir).DOWN
    for agent, x in zip(wh.agents, (0, 2)):  # agent_0 above the goal, agent_1 elsewhere
        agent.x, agent.y, agent.dir = x, 0, down
    wh.request_queue = [wh.shelfs[0]]  # the shelf at (0, 0)
    wh._recalc_grid()
    _, first, *_ = env.step({"agent_0": 4, "agent_1": 0})  # load
    _, second, *_, infos = env.step({"agent_0": 1, "agent_1": 0})  # onto the goal: delivered
    assert first == {"agent_0": 0.0, "agent_1": 0.0} and second == {"agent_0": 1.0, "agent_1": 0.0}
    assert infos["agent_0"]["reward_components"] == {"delivery": 1.0}


def test_state_fixed_size_and_adjacency_symmetric():
    env = make("rware-tiny-4ag", comm_radius=3.0)
    env.reset(seed=1)
    shapes = set()
    for _ in range(30):
        env.step({a: env.action_space(a).sample() for a in env.agents})
        state = env.state()
        assert state.dtype == np.float32 and env.state_space.contains(state)
        shapes.add(state.shape)
        adj = env.adjacency()
        assert adj.shape == (4, 4) and adj.dtype == np.uint8
        assert (adj == adj.T).all() and not adj.diagonal().any()
    assert shapes == {env.state_space.shape} == {(8 * 4 + 2 * 4 + 2 * 2,)}


@pytest.mark.parametrize("resolution", [64, 128, 384])
def test_render_shape_determinism_and_requests(resolution):
    env = make("rware-tiny-2ag", resolution=resolution)
    env.reset(seed=3)
    frame = env.render()
    assert frame.shape == (resolution, resolution, 3) and frame.dtype == np.uint8
    assert (frame == env.render()).all()
    requested = (frame == np.array(REQUESTED, np.uint8)).all(-1)
    cell = resolution // max(env.grid_shape)
    assert requested.sum() >= 0.5 * len(env.warehouse.request_queue) * cell * cell
    twin = make("rware-tiny-2ag", resolution=resolution)
    twin.reset(seed=3)
    assert (twin.render() == frame).all()


def test_prompt_depends_on_config():
    two, four = make("rware-tiny-2ag").prompt, make("rware-tiny-4ag").prompt
    assert two != four and two.startswith("Two agents") and four.startswith("Four agents")


@pytest.mark.parametrize("overrides", [
    {"layout": "x.q/..g"}, {"layout": "x.g/.."}, {"layout": "x../..."}, {"layout": "g../..."},
    {"n_agents": 0}, {"resolution": 0}, {"size": "huge"}, {"difficulty": "brutal"}, {"comm_radius": -1.0},
])
def test_bad_overrides_raise(overrides):
    (key, value), = overrides.items()
    with pytest.raises(ValueError, match=re.escape(f"{key}={value!r}")):
        make("rware-tiny-2ag", **overrides)


def test_layout_override():
    env = make("rware-tiny-2ag", layout=LAYOUT)
    env.reset(seed=0)
    assert env.grid_shape == (4, 3) and env.goals == [(1, 3)]
    assert len(env.warehouse.shelfs) == 4
    assert "custom" in env.prompt


def test_expert_beats_random():
    env = make("rware-tiny-2ag")
    expert = make_expert(env, ExpertKnobs(), seed=0)
    env.reset(seed=0)
    expert.reset(seed=0)
    expert_return, steps = run_episode(env, expert.act, seed=0)
    rng = np.random.default_rng(0)
    random_return, _ = run_episode(env, lambda: {a: int(rng.integers(5)) for a in env.agents}, seed=0)
    assert steps == 500 and expert_return >= 20 and random_return <= 2
