"""``RwareBatch`` equals the reference ``rware`` warehouse step for step; its TorchRL env and training path."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import networkx as nx
import numpy as np
import pytest
import torch
from omegaconf import OmegaConf
from rware.warehouse import Direction
from torchrl.envs.utils import check_env_specs

from marl_vlcm import cli
from marl_vlcm.critics.mlp.config import MlpCriticConfig
from marl_vlcm.envs import make_config, names
from marl_vlcm.envs.rware import RwareBatch, RwareConfig
from marl_vlcm.envs.rware.commit_graph import commits
from marl_vlcm.envs.rware.differential import compare
from marl_vlcm.envs.rware.env import RwareWorld
from marl_vlcm.envs.torchrl_env import make_train_env
from marl_vlcm.jobs.train import Trainer, validate
from marl_vlcm.jobs.train_config import EnvConfig, LoggerConfig, TrainConfig

from conftest import TINY_TRAIN

RWARE = [name for name in names() if name.startswith("rware")]
CROWDED = {"layout": "g..x/..../x..x/xxxx", "n_agents": 8, "difficulty": "hard", "max_steps": 50}
OPEN = "..../..../..../..../xgxx"  # 4x5, nearly all corridor: room for hand-placed collisions
NOOP, FORWARD, LEFT, RIGHT, TOGGLE = range(5)
UP, DOWN, WEST, EAST = (d.value for d in Direction)


@pytest.mark.parametrize("name", RWARE)
def test_random_actions_equal_reference(name: str) -> None:
    """Every registered size, agent count and difficulty (request queues of 1 to 8), episodes restarted."""
    report = compare(make_config(name, max_steps=100), num_worlds=2, steps_per_world=150, policy="random",
                     seed=7, check_views_every=25)
    assert report.episodes == 4


@pytest.mark.parametrize(("name", "overrides", "policy"), [
    ("rware-tiny-2ag", {}, "expert"),
    ("rware-tiny-4ag-hard", {}, "noisy-expert"),
    ("rware-small-4ag-easy", {"sensor_range": 2}, "noisy-expert"),
])
def test_scripted_expert_equal_reference(name: str, overrides: dict, policy: str) -> None:
    """The expert delivers shelves, so the request-queue replacement and its draws are compared too."""
    report = compare(make_config(name, **overrides), num_worlds=2, steps_per_world=250, policy=policy, seed=3)
    assert report.deliveries >= 5


@pytest.mark.parametrize("overrides", [
    CROWDED,
    {"layout": "..g/x.x", "n_agents": 3, "difficulty": "hard", "max_steps": 40},
    {"layout": "x.x/x.x/.../.g.", "n_agents": 2, "sensor_range": 3, "max_steps": 60},
])
def test_custom_layouts_equal_reference(overrides: dict) -> None:
    report = compare(make_config("rware-tiny-4ag", **overrides), num_worlds=4, steps_per_world=120,
                     policy="random", seed=11, check_views_every=20)
    if overrides is CROWDED:
        assert report.tie_worlds > 0  # equal-length chains competing for a cell were met and matched


@pytest.mark.slow
@pytest.mark.parametrize("name", ["rware-tiny-2ag", "rware-tiny-4ag", "rware-small-4ag"])
def test_million_steps_equal_reference(name: str) -> None:
    report = compare(make_config(name), num_worlds=16, steps_per_world=62_500, policy="random", seed=1000)
    assert report.steps == 1_000_000


def place(world: RwareWorld, batch: RwareBatch, cells: list[tuple[int, int]], headings: list[int]) -> None:
    """Put the agents of the reference world and of batch world 0 on ``cells`` (x, y) facing ``headings``."""
    wh = world.warehouse
    for agent, (x, y), d in zip(wh.agents, cells, headings):
        agent.x, agent.y, agent.dir = x, y, Direction(d)
    wh._recalc_grid()
    batch.cell[0] = [batch._padded(x, y) for x, y in cells]
    batch.dir[0] = headings
    batch.agent_grid[0] = 0
    batch.agent_grid[0, batch.cell[0]] = np.arange(1, len(cells) + 1)


def step_both(world: RwareWorld, batch: RwareBatch, actions: list[int]) -> list[tuple[int, int]]:
    """One step of both; asserts equal observations and rewards, returns the agents' cells."""
    ref_obs, ref_rewards, *_ = world.warehouse.step(actions)
    obs, rewards, _ = batch.step(np.array([actions]))
    np.testing.assert_array_equal(np.stack(ref_obs), obs[0])
    np.testing.assert_array_equal(np.asarray(ref_rewards, np.float32), rewards[0])
    return [(int(a.x), int(a.y)) for a in world.warehouse.agents]


def scene(n_agents: int) -> tuple[RwareWorld, RwareBatch]:
    config = make_config("rware-tiny-4ag", layout=OPEN, n_agents=n_agents, difficulty="hard")
    world, batch = RwareWorld(config), RwareBatch(config, 1)
    world.warehouse.reset(seed=0)
    batch.reset([0])
    return world, batch


@pytest.mark.parametrize(("cells", "headings", "actions", "after"), [
    # a four-cycle rotates
    ([(0, 0), (1, 0), (1, 1), (0, 1)], [EAST, DOWN, WEST, UP], [FORWARD] * 4, [(1, 0), (1, 1), (0, 1), (0, 0)]),
    # a two-cycle (a swap) cannot move
    ([(0, 0), (1, 0)], [EAST, WEST], [FORWARD] * 2, [(0, 0), (1, 0)]),
    # a chain into a free cell moves as one
    ([(0, 0), (1, 0), (2, 0)], [EAST, EAST, EAST], [FORWARD] * 3, [(1, 0), (2, 0), (3, 0)]),
    # a chain ending at a standing agent fails
    ([(0, 0), (1, 0), (2, 0)], [EAST, EAST, EAST], [FORWARD, FORWARD, NOOP], [(0, 0), (1, 0), (2, 0)]),
    # two agents into one free cell: the longer chain wins
    ([(0, 2), (1, 2), (3, 2)], [EAST, EAST, WEST], [FORWARD] * 3, [(1, 2), (2, 2), (3, 2)]),
    # a tie between equal chains: rware's networkx order decides (only one of them moves)
    ([(1, 2), (3, 2)], [EAST, WEST], [FORWARD] * 2, None),
    # facing the wall: FORWARD stays
    ([(0, 0), (3, 0)], [WEST, EAST], [FORWARD] * 2, [(0, 0), (3, 0)]),
])
def test_movement_rules(cells, headings, actions, after) -> None:
    world, batch = scene(len(cells))
    place(world, batch, cells, headings)
    moved = step_both(world, batch, actions)
    if after is None:
        assert sum(m != c for m, c in zip(moved, cells)) == 1
    else:
        assert moved == after


def networkx_commits(starts: list[tuple[int, int]], targets: list[tuple[int, int]]) -> list[bool]:
    """The networkx calls of rware's ``Warehouse.step``, on one world's agent cells and targets."""
    graph = nx.DiGraph()
    for start, target in zip(starts, targets):
        graph.add_edge(start, target)
    agent_at = {start: i for i, start in enumerate(starts)}
    committed = [False] * len(starts)
    for component in [graph.subgraph(c).copy() for c in nx.weakly_connected_components(graph)]:
        try:
            cycle = nx.algorithms.find_cycle(component)
            if len(cycle) == 2:
                continue
            nodes = [edge[0] for edge in cycle]
        except nx.NetworkXNoCycle:
            nodes = nx.algorithms.dag_longest_path(component)
        for node in nodes:
            if node in agent_at:
                committed[agent_at[node]] = True
    return committed


def test_commit_graph_visits_in_networkx_order() -> None:
    """Random crowded worlds of 2-8 agents (cycles, swaps, chains, ties between equal chains, components
    large and small against the graph): the plain-Python resolution equals rware's networkx calls."""
    rng = np.random.default_rng(0)
    steps = [(0, 0), (0, -1), (0, 1), (-1, 0), (1, 0)]
    for _ in range(3000):
        n, width, height = int(rng.integers(2, 9)), int(rng.integers(3, 7)), int(rng.integers(3, 7))
        cells = rng.choice(width * height, size=n, replace=False)
        starts = [(int(c % width), int(c // width)) for c in cells]
        targets = []
        for x, y in starts:
            dx, dy = steps[rng.integers(5)]
            targets.append((min(max(x + dx, 0), width - 1), min(max(y + dy, 0), height - 1)))
        assert commits(starts, targets) == networkx_commits(starts, targets), (starts, targets)


def test_loaded_agent_is_blocked_by_a_standing_shelf_but_follows_a_carried_one() -> None:
    config = make_config("rware-tiny-4ag", layout="x.x/.../.g.", n_agents=2, difficulty="hard")
    world, batch = RwareWorld(config), RwareBatch(config, 1)
    world.warehouse.reset(seed=0)
    batch.reset([0])
    place(world, batch, [(0, 0), (1, 2)], [EAST, UP])
    step_both(world, batch, [TOGGLE, NOOP])  # lift the shelf at (0, 0)
    assert step_both(world, batch, [FORWARD, NOOP])[0] == (1, 0)  # into the corridor with it
    assert step_both(world, batch, [FORWARD, NOOP])[0] == (1, 0)  # (2, 0) holds a standing shelf: blocked
    step_both(world, batch, [TOGGLE, NOOP])  # a shelf cannot be put down on a corridor
    assert batch.carrying[0, 0] > 0
    place(world, batch, [(1, 0), (2, 0)], [EAST, DOWN])  # the other agent stands under the shelf at (2, 0)
    step_both(world, batch, [NOOP, TOGGLE])  # and lifts it
    assert step_both(world, batch, [FORWARD, FORWARD]) == [(2, 0), (2, 1)]  # a carried shelf moves away: follow
    step_both(world, batch, [TOGGLE, NOOP])  # put down on the empty shelf slot
    assert batch.carrying[0, 0] == 0 and world.warehouse.agents[0].carrying_shelf is None


def test_views_equal_reference() -> None:
    """``state()``, ``adjacency()`` and the BEV frames match the PettingZoo world's, world by world."""
    config = make_config("rware-tiny-4ag", resolution=96)
    worlds = [RwareWorld(config) for _ in range(3)]
    batch = RwareBatch(config, 3)
    batch.reset([5, 6, 7])
    for b, world in enumerate(worlds):
        world.warehouse.reset(seed=5 + b)
    rng = np.random.default_rng(0)
    for _ in range(40):
        actions = rng.integers(5, size=(3, 4))
        batch.step(actions)
        for b, world in enumerate(worlds):
            world.warehouse.step(list(actions[b]))
    state, adjacency, frames = batch.state(), batch.adjacency(), batch.frames()
    for b, world in enumerate(worlds):
        np.testing.assert_array_equal(world.state(), state[b])
        np.testing.assert_array_equal(world.adjacency(), adjacency[b])
        np.testing.assert_array_equal(world.render(), frames[b])


@pytest.mark.parametrize(("overrides", "message"), [
    ({"layout": "gx", "n_agents": 3}, "n_agents=3 is invalid: the (1, 2) warehouse has only 2 cells"),
    ({"layout": "gxx", "n_agents": 2, "difficulty": "easy"}, "requests 4 shelves but the warehouse has only 2"),
])
def test_bad_worlds_fail_as_the_reference_does(overrides: dict, message: str) -> None:
    config = make_config("rware-tiny-2ag", **overrides)
    with pytest.raises(ValueError) as reference:
        RwareWorld(config)
    with pytest.raises(ValueError) as batched:
        RwareBatch(config, 4)
    assert str(reference.value) == str(batched.value) and message in str(batched.value)


def test_unsupported_option_fails_before_work() -> None:
    @dataclasses.dataclass
    class WithMessages(RwareConfig):
        msg_bits: int = 0

    RwareBatch(WithMessages(), 2)  # at its default the option changes nothing
    with pytest.raises(ValueError, match=r"msg_bits=2 is not supported by the batched warehouse \(supported "
                                         r"options: size, n_agents, .*\); train with env.backend=reference"):
        RwareBatch(WithMessages(msg_bits=2), 2)


def test_layout_without_goal_fails_before_work() -> None:
    with pytest.raises(ValueError, match="it needs at least one goal"):
        make_config("rware-tiny-2ag", layout="x../...")


def test_bad_batch_arguments() -> None:
    config = make_config("rware-tiny-2ag")
    with pytest.raises(ValueError, match="num_worlds=0 is invalid"):
        RwareBatch(config, 0)
    batch = RwareBatch(config, 2)
    with pytest.raises(ValueError, match="seeds has 1 entries, expected num_worlds=2"):
        batch.reset([0])
    batch.reset([0, 1])
    with pytest.raises(ValueError, match=r"actions has shape \(2,\), expected \(2, 2\)"):
        batch.step(np.zeros(2, int))
    with pytest.raises(ValueError, match=r"actions must lie in \[0, 5\)"):
        batch.step(np.full((2, 2), 5))


def test_torchrl_env_matches_the_reference_path() -> None:
    batched = make_train_env("rware-tiny-4ag", 3, seed=0, max_steps=12, bev_resolution=64)
    reference = make_train_env("rware-tiny-4ag", 3, seed=0, max_steps=12, bev_resolution=64, backend="reference")
    check_env_specs(batched)
    for attr in ("observation_spec", "full_action_spec", "full_reward_spec", "full_done_spec"):
        a, b = getattr(batched, attr), getattr(reference, attr)
        assert set(a.keys(True, True)) == set(b.keys(True, True)), attr
        for key in a.keys(True, True):
            assert (a[key].shape, a[key].dtype, type(a[key])) == (b[key].shape, b[key].dtype, type(b[key])), key
    rollout = batched.rollout(30, break_when_any_done=False)
    assert int(rollout["next", "done"].sum()) == 3 * 2  # truncated at steps 12 and 24, then reset
    assert rollout["next", "frame"].shape == (3, 30, 64, 64, 3)
    with pytest.raises(ValueError, match=r"backend='jax' is invalid: expected one of \['batched', 'reference'\]"):
        make_train_env("rware-tiny-4ag", 2, backend="jax")


TINY = [*TINY_TRAIN, "eval.video=false"]


@pytest.mark.parametrize("backend", ["batched", "reference"])
def test_train_with_each_backend(backend: str, tmp_path: Path) -> None:
    run_dir = tmp_path / backend
    cli.main(["train", "env=rware-tiny-4ag", f"env.backend={backend}", f"run_dir={run_dir}", *TINY])
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["frames"] == 160 and "eval/team_return" in summary["curve"][-1]


def test_bad_backend_fails_before_work(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=r"env.backend='numba' is invalid: expected one of \['batched', "):
        validate(tiny_config(tmp_path / "bad", env={"backend": "numba"}))
    assert not (tmp_path / "bad").exists()


def tiny_config(run_dir: Path, **overrides) -> TrainConfig:
    cfg = OmegaConf.structured(TrainConfig(env=EnvConfig(name="rware-tiny-4ag", num_envs=4, max_steps=10),
                                           critic=MlpCriticConfig(hidden=[16]), run_dir=str(run_dir),
                                           total_frames=240, frames_per_batch=80, logger=LoggerConfig(wandb=False),
                                           checkpoint_every=1))
    cfg.actor.hidden, cfg.algorithm.minibatches, cfg.algorithm.epochs = [16], 2, 2
    cfg.eval.episodes = 0
    return OmegaConf.to_object(OmegaConf.merge(cfg, overrides))


def test_resume_is_exact_on_the_batched_warehouse(tmp_path: Path) -> None:
    uninterrupted = Trainer(tiny_config(tmp_path / "a"))
    uninterrupted.train()
    killed = Trainer(tiny_config(tmp_path / "b"))
    metrics = killed._iteration()
    killed.history.append(metrics)
    killed._save()
    killed.collector.shutdown()
    resumed = Trainer(tiny_config(tmp_path / "b", resume=True))
    assert resumed.iteration == 1
    resumed.train()
    a, b = uninterrupted.learner.state_dict(), resumed.learner.state_dict()
    for key in a:
        torch.testing.assert_close(a[key], b[key], rtol=0, atol=0, msg=key)
