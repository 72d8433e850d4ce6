"""Contract tests run over every registered world name."""

from __future__ import annotations

import numpy as np
import pytest
from pettingzoo.test import parallel_api_test, parallel_seed_test

from marl_vlcm.envs import MultiAgentWorld, make, make_config, names

ALL = names()


@pytest.mark.parametrize("name", ALL)
def test_parallel_api(name: str) -> None:
    parallel_api_test(make(name, max_steps=30), num_cycles=40)


@pytest.mark.parametrize("name", ALL)
def test_seed_reproducible(name: str) -> None:
    parallel_seed_test(lambda: make(name, max_steps=20), num_cycles=20)


def test_parallel_api_without_the_planner_hint() -> None:
    parallel_api_test(make("offroad-3ag", max_steps=30, planner_hint=False), num_cycles=40)


@pytest.mark.parametrize(("name", "overrides"),
                         [(name, {}) for name in ALL] + [("offroad-3ag", {"planner_hint": False})])
def test_world_contract(name: str, overrides: dict) -> None:
    env = make(name, max_steps=15, resolution=64, **overrides)
    assert isinstance(env, MultiAgentWorld)
    env.reset(seed=3)
    n = env.n_agents
    for _ in range(15):
        assert env.state().shape == env.state_space.shape and env.state().dtype == np.float32
        adj = env.adjacency()
        assert adj.shape == (n, n) and adj.dtype == np.uint8
        assert np.array_equal(adj, adj.T) and not adj.diagonal().any() and set(np.unique(adj)) <= {0, 1}
        frame = env.render()
        assert frame.shape == (64, 64, 3) and frame.dtype == np.uint8
        actions = {a: env.action_space(a).sample() for a in env.agents}
        _, rewards, terms, truncs, infos = env.step(actions)
        assert set(rewards) == set(actions)
        assert all("reward_components" in infos[a] for a in actions)
        if not env.agents:
            break
    assert isinstance(env.prompt, str) and len(env.prompt) > 20


@pytest.mark.parametrize("name", ALL)
def test_render_deterministic(name: str) -> None:
    frames = []
    for _ in range(2):
        env = make(name, resolution=96)
        env.reset(seed=5)
        for i, agent in enumerate(env.possible_agents):
            env.action_space(agent).seed(i)
        for _ in range(3):
            env.step({a: env.action_space(a).sample() for a in env.agents})
        frames.append(env.render())
    assert np.array_equal(frames[0], frames[1])


def test_prompt_depends_on_config() -> None:
    assert make("rware-tiny-2ag").prompt != make("rware-tiny-4ag").prompt
    assert make("offroad-3ag").prompt != make("offroad-3ag", n_agents=4).prompt


@pytest.mark.parametrize(
    ("name", "overrides", "fragment"),
    [
        ("rware-huge-99ag", {}, "valid names"),
        ("rware-tiny-2ag", {"n_agents": 0}, "n_agents=0"),
        ("rware-tiny-2ag", {"resolution": 0}, "resolution=0"),
        ("rware-tiny-2ag", {"layout": "xx/q."}, "layout"),
        ("rware-tiny-2ag", {"colour": "red"}, "valid keys"),
        ("offroad-3ag", {"n_agents": 0}, "n_agents=0"),
        ("offroad-3ag", {"map_size": 0}, "map_size=0"),
        ("offroad-3ag", {"resolution": 1000}, "resolution=1000"),
        ("offroad-3ag", {"speed": 3}, "valid keys"),
        ("offroad-3ag", {"planner_hint": "off"}, "planner_hint='off' is invalid"),
        ("rware-tiny-2ag", {"planner_hint": False}, "valid keys"),
    ],
)
def test_bad_input_names_value(name: str, overrides: dict, fragment: str) -> None:
    with pytest.raises(ValueError, match=fragment.replace("[", r"\[")):
        make(name, **overrides)


def test_make_config_applies_name_defaults() -> None:
    assert make_config("rware-small-4ag-hard").difficulty == "hard"
    assert make_config("offroad-3ag", n_agents=4).n_agents == 4
