"""Offroad world: batched simulator, terrain, rewards, episode ends, rendering, prompt and expert."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import ndimage

from marl_vlcm.envs import ExpertKnobs, make, make_expert
from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.terrain import STEPS, CostToGo, Terrain, fractal_heights, make_terrain
from marl_vlcm.envs.offroad.world import COMPONENTS, HINT_SCALE, OBS_BOUND, OffroadBatch

HINT = slice(10, 13)  # planner hint entries of an observation: (cos, sin) in the robot frame, cost-to-go


def _free_strip(env, length: int, half_width: int = 3) -> tuple[int, int]:
    """``(row, col)`` of the first horizontal strip of safe cells ``length`` long and ``2 hw + 1`` wide."""
    safe = np.asarray(env.terrain.safe)
    for row in range(half_width, safe.shape[0] - half_width):
        for col in range(safe.shape[1] - length):
            if safe[row - half_width:row + half_width + 1, col:col + length].all():
                return row, col
    raise AssertionError("no free strip on this terrain")


def _centre(env, row: int, col: int) -> np.ndarray:
    return (np.array([col, row]) + 0.5) * env.config.cell_size


def _run_expert(env, seed: int, knobs: ExpertKnobs | None = None) -> tuple[bool, int, float]:
    """Roll one episode; returns (all goals reached, collision count, smallest robot gap)."""
    expert = make_expert(env, knobs, seed=seed)
    env.reset(seed=seed)
    expert.reset(seed=seed)
    hits, gap = 0, np.inf
    while env.agents:
        _, _, _, _, infos = env.step(expert.act())
        hits += sum(info["robot_collision"] or info["terrain_collision"] for info in infos.values())
        pos = env.batch.pos[0]
        dist = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 1e9
        gap = min(gap, dist.min())
    return bool(env.batch.reached.all()), hits, gap


@pytest.mark.parametrize("constraint", ["none", "avoid_rough", "keep_out_south", "stay_close"])
def test_batched_step_equals_single_worlds(constraint):
    env = make("offroad-3ag", constraint=constraint)
    n_worlds, steps = 64 if constraint == "none" else 16, 25
    batch = OffroadBatch(env.config, n_worlds)
    actions = np.random.default_rng(0).uniform(-1, 1, (steps, n_worlds, env.n_agents, 2))
    batch_obs = [batch.reset(seed=100)]
    batch_out = []
    for t in range(steps):
        obs, rewards, terminated, truncated, _ = batch.step(actions[t])
        batch_obs.append(obs)
        batch_out.append((rewards, terminated, truncated, {k: v.copy() for k, v in batch.constraint_terms.items()}))
    for b in range(n_worlds):
        obs, _ = env.reset(seed=100 + b)
        np.testing.assert_array_equal(np.stack(list(obs.values())), batch_obs[0][b])
        for t in range(steps):
            obs, rewards, terms, truncs, infos = env.step(dict(zip(env.possible_agents, actions[t, b])))
            np.testing.assert_allclose(np.stack(list(obs.values())), batch_obs[t + 1][b], atol=1e-6)
            np.testing.assert_allclose(list(rewards.values()), batch_out[t][0][b], atol=1e-12)
            for name, term in batch_out[t][3].items():
                np.testing.assert_allclose([infos[a]["constraint_terms"][name] for a in env.possible_agents],
                                           term[b], atol=1e-12)
            assert terms["agent_0"] == batch_out[t][1][b] and truncs["agent_0"] == batch_out[t][2][b]


def test_terrain_deterministic_and_bounded():
    np.testing.assert_array_equal(fractal_heights(64, 3), fractal_heights(64, 3))
    assert not np.array_equal(fractal_heights(64, 3), fractal_heights(64, 4))
    env = make("offroad-3ag", terrain_seed=3)
    assert env.terrain is make("offroad-5ag", terrain_seed=3).terrain  # cached by terrain settings
    trav = env.terrain.traversability
    assert trav.min() >= 0.0 and trav.max() <= 1.0
    assert 0.6 < env.terrain.passable.mean() < 1.0 and np.array_equal(env.terrain.passable, trav > 0)
    assert ndimage.label(env.terrain.passable)[1] == 1 and ndimage.label(env.terrain.safe)[1] == 1
    strict = make_terrain(3, 64, 0.5, 15.0, 30.0, 0.7)
    assert strict.passable.sum() < env.terrain.passable.sum()  # a lower roll limit blocks more ground


def test_starts_and_goals_depend_on_reset_seed():
    env = make("offroad-3ag")
    env.reset(seed=7)
    first = env.batch.pos.copy(), env.batch.goal.copy()
    env.reset(seed=7)
    np.testing.assert_array_equal(first[0], env.batch.pos)
    env.reset(seed=8)
    assert not np.array_equal(first[1], env.batch.goal)
    safe = np.asarray(env.terrain.safe)
    row, col, _ = env.terrain.cells(np.concatenate([env.batch.pos[0], env.batch.goal[0]]))
    assert safe[row, col].all()


def test_reward_components_and_team_reward():
    env = make("offroad-3ag")
    env.reset(seed=1)
    for _ in range(10):
        _, rewards, _, _, infos = env.step({a: env.action_space(a).sample() for a in env.agents})
        team = np.mean(list(rewards.values()))
        for agent, info in infos.items():
            assert set(info["reward_components"]) == set(COMPONENTS)
            assert rewards[agent] == pytest.approx(sum(info["reward_components"].values()))
            assert info["team_reward"] == pytest.approx(team)
    obs, _ = env.reset(seed=1)
    assert all(env.observation_space(a).contains(o) for a, o in obs.items())
    assert env.state().shape == env.state_space.shape and env.adjacency().shape == (3, 3)


def test_robot_collision_is_penalised_and_blocked():
    env = make("offroad-2ag")
    row, col = _free_strip(env, 8)
    starts = np.stack([_centre(env, row, col + 2), _centre(env, row, col + 4)])  # 1 m apart
    env.reset(seed=0, options={"starts": starts, "goals": starts[::-1], "headings": [0.0, np.pi]})
    _, rewards, _, _, infos = env.step({"agent_0": [1.0, 0.0], "agent_1": [1.0, 0.0]})
    for agent in env.possible_agents:
        assert infos[agent]["robot_collision"]
        assert infos[agent]["reward_components"]["collision"] == -env.config.collision_penalty
    np.testing.assert_array_equal(env.batch.pos[0], starts)  # both fell back to their old poses


def test_untraversable_ground_is_penalised_and_blocked():
    env = make("offroad-2ag")
    passable = np.asarray(env.terrain.passable)
    rows, cols = np.nonzero(passable[:, :-1] & ~passable[:, 1:])  # a passable cell with a wall to the east
    start = _centre(env, rows[0], cols[0])
    far = _centre(env, *np.argwhere(np.asarray(env.terrain.safe))[-1])
    env.reset(seed=0, options={"starts": [start, far], "goals": [far, start], "headings": [0.0, 0.0]})
    _, _, _, _, infos = env.step({"agent_0": [1.0, 0.0], "agent_1": [0.0, 0.0]})
    assert infos["agent_0"]["terrain_collision"] and not infos["agent_1"]["terrain_collision"]
    assert infos["agent_0"]["reward_components"]["collision"] == -env.config.collision_penalty
    np.testing.assert_array_equal(env.batch.pos[0, 0], start)


def test_termination_when_all_goals_reached():
    env = make("offroad-3ag")
    env.reset(seed=2)
    goals = env.batch.goal[0].copy()
    env.reset(seed=2, options={"starts": goals + [0.3, 0.0]})
    _, rewards, terms, truncs, infos = env.step({a: [0.0, 0.0] for a in env.agents})
    assert all(terms.values()) and not any(truncs.values()) and env.agents == []
    assert all(info["reward_components"]["goal"] == env.config.goal_bonus and info["reached_goal"]
               for info in infos.values())
    batch = env.batch  # a finished world stays still and pays nothing more
    _, rewards, terminated, _, _ = batch.step(np.ones((1, 3, 2)))
    assert not rewards.any() and not terminated.any()


def test_truncation_at_max_steps():
    env = make("offroad-3ag", max_steps=5)
    env.reset(seed=0)
    for t in range(5):
        _, _, terms, truncs, _ = env.step({a: [0.0, 0.5] for a in env.agents})
        assert all(truncs.values()) == (t == 4) and not any(terms.values())
    assert env.agents == []


def test_render_shape_determinism_and_trails():
    frames = []
    for _ in range(2):
        env = make("offroad-3ag")
        env.reset(seed=4)
        frames.append([env.render()])
        rng = np.random.default_rng(0)
        trail_pixels = [0]
        for _ in range(30):
            env.step({a: [1.0, rng.uniform(-0.3, 0.3)] for a in env.agents})
            frames[-1].append(env.render())
            trail_pixels.append(int((env.renderer.layer != env.renderer.background).any(-1).sum()))
        assert np.all(np.diff(trail_pixels) >= 0) and trail_pixels[-1] > trail_pixels[1] > 0
    for a, b in zip(*frames):
        assert a.shape == (128, 128, 3) and a.dtype == np.uint8
        np.testing.assert_array_equal(a, b)
    for resolution in (64, 384):
        env = make("offroad-2ag", resolution=resolution)
        env.reset(seed=0)
        assert env.render().shape == (resolution, resolution, 3)


def test_prompt_changes_with_agents_constraint_and_goals():
    three, five = make("offroad-3ag"), make("offroad-5ag")
    assert three.prompt.startswith("Three Jackal robots") and five.prompt.startswith("Five Jackal robots")
    assert "highly traversable" in three.prompt
    rough = make("offroad-3ag", constraint="avoid_rough").prompt
    assert rough != three.prompt and "penalised" in rough
    three.reset(seed=0)
    first = three.prompt
    three.reset(seed=1)
    assert "Goals:" in first and first != three.prompt


@pytest.mark.parametrize("override", [{"n_agents": 0}, {"map_size": 0}, {"map_size": 8}, {"resolution": 0},
                                      {"action_type": "joystick"}, {"constraint": "fly"}, {"dt": -0.1},
                                      {"planner_hint": "no"}])
def test_bad_overrides_raise(override):
    (key, value), = override.items()
    with pytest.raises(ValueError, match=key):
        make("offroad-3ag", **override)


def test_discrete_actions():
    env = make("offroad-3ag-discrete")
    env.reset(seed=0)
    assert env.action_space("agent_0").n == 15
    _, rewards, _, _, _ = env.step({a: env.action_space(a).sample() for a in env.agents})
    assert len(rewards) == 3


@pytest.mark.parametrize("name,seed", [("offroad-3ag", 0), ("offroad-3ag", 1), ("offroad-5ag", 2),
                                       ("offroad-3ag-discrete", 3)])
def test_expert_reaches_all_goals_without_collision(name, seed):
    reached, hits, gap = _run_expert(make(name), seed)
    env = make(name)
    assert reached and hits == 0 and gap >= 2 * env.config.robot_radius


def test_planner_hint_off_drops_its_three_columns_and_the_expert_still_plans():
    """``planner_hint=false``: the same episode, observed without the hint's columns (the last three of the own
    part); the expert, which plans on its own cost map, drives the same way."""
    from marl_vlcm.envs.offroad.config import OWN_FEATURES

    runs = {}
    for hint in (True, False):
        env = make("offroad-3ag", planner_hint=hint)
        expert = make_expert(env, None, seed=4)
        obs, _ = env.reset(seed=4)
        expert.reset(seed=4)
        trace = [np.stack(list(obs.values()))]
        for _ in range(20):
            obs, *_ = env.step(expert.act())
            trace.append(np.stack(list(obs.values())))
        runs[hint] = np.stack(trace)
    assert runs[False].shape[-1] == runs[True].shape[-1] - 3 == make("offroad-3ag", planner_hint=False).batch.obs_dim
    hint = slice(OWN_FEATURES - 3, OWN_FEATURES)
    np.testing.assert_array_equal(np.delete(runs[True], np.r_[hint], -1), runs[False])
    reached, hits, _ = _run_expert(make("offroad-3ag", planner_hint=False), 0)
    assert reached and hits == 0


def test_expert_orca_head_on_swap():
    """Two robots swapping ends of a straight strip must sidestep each other (ORCA), not just brake."""
    env = make("offroad-2ag")
    row, col = _free_strip(env, 20)
    a, b = _centre(env, row, col + 2), _centre(env, row, col + 17)  # 7.5 m apart, facing each other
    expert = make_expert(env, ExpertKnobs(), seed=0)
    env.reset(seed=0, options={"starts": [a, b], "goals": [b, a], "headings": [0.0, np.pi]})
    expert.reset(seed=0)
    lateral, hits = 0.0, 0
    while env.agents:
        _, _, _, _, infos = env.step(expert.act())
        hits += sum(info["robot_collision"] for info in infos.values())
        lateral = max(lateral, np.abs(env.batch.pos[0, :, 1] - a[1]).max())
    assert env.batch.reached.all() and hits == 0
    assert lateral > env.config.robot_radius


def test_expert_knobs_degrade():
    env = make("offroad-3ag", max_steps=200)
    _run_expert(env, 0, ExpertKnobs(miss_goal_prob=1.0))
    assert not env.batch.reached.any()
    _, hits, _ = _run_expert(env, 0, ExpertKnobs(collision_prob=1.0))
    assert hits > 0


@pytest.mark.slow
def test_expert_success_rate_over_100_episodes():
    """The issue's bar: all goals and no collision in at least 95 of 100 seeded episodes."""
    env = make("offroad-3ag")
    runs = [_run_expert(env, 1000 + seed) for seed in range(100)]
    assert sum(reached and hits == 0 for reached, hits, _ in runs) >= 95


def _synthetic_batch(passable: np.ndarray, n_worlds: int = 1) -> OffroadBatch:
    """A one-robot batch on a flat terrain whose passable cells are ``passable`` (all fully traversable)."""
    config = OffroadConfig(n_agents=1)
    batch = OffroadBatch(config, n_worlds)
    passable = passable.copy()
    trav = passable.astype(float)
    safe = ndimage.binary_erosion(passable, np.ones((3, 3), bool), border_value=0)
    batch.terrain = Terrain(np.zeros_like(trav), trav, passable, safe, config.cell_size)
    batch.planner = CostToGo(batch.terrain, config.rough_weight, capacity=2)
    return batch


def _hint(batch: OffroadBatch, start, goal, heading: float) -> np.ndarray:
    obs = batch.reset(0, starts=np.array([[start]]), goals=np.array([[goal]]), headings=np.array([[heading]]))
    return obs[0, 0, HINT]


def test_planner_hint_points_at_goal_on_open_ground():
    batch = _synthetic_batch(np.ones((64, 64), bool))
    hint = _hint(batch, (5.25, 16.25), (25.25, 16.25), 0.0)
    np.testing.assert_allclose(hint[:2], [1.0, 0.0], atol=1e-6)  # straight ahead
    assert hint[2] == pytest.approx(20.0 / (HINT_SCALE * batch.config.extent), rel=0.05)
    hint = _hint(batch, (5.25, 16.25), (25.25, 16.25), np.pi / 2)  # facing +y: the goal is to the right
    np.testing.assert_allclose(hint[:2], [0.0, -1.0], atol=1e-6)
    hint = _hint(batch, (25.0, 16.1), (25.25, 16.25), 0.0)  # in the goal cell: toward the goal itself
    np.testing.assert_allclose(hint[:2], np.array([0.25, 0.15]) / np.hypot(0.25, 0.15), atol=1e-5)
    assert hint[2] == 0.0


def test_planner_hint_routes_around_a_wall():
    passable = np.ones((64, 64), bool)
    passable[:48, 30:32] = False  # a wall x in [15, 16) m, y in [0, 24) m, open above
    batch = _synthetic_batch(passable)
    start, goal = (10.25, 8.25), (25.25, 8.25)
    hint = _hint(batch, start, goal, 0.0)
    assert np.hypot(*hint[:2]) == pytest.approx(1.0)
    assert hint[1] > 0.7  # mostly "left" (+y), toward the gap, not at the goal straight ahead
    assert hint[2] * HINT_SCALE * batch.config.extent > 2 * (goal[0] - start[0])  # the detour costs more
    # following the hint cell by cell reaches the goal cell without entering the wall
    size, (row, col) = batch.terrain.size, (int(start[1] / 0.5), int(start[0] / 0.5))
    goal_cell = (int(goal[1] / 0.5), int(goal[0] / 0.5))
    for _ in range(200):
        step = batch._descent[0, 0, row * size + col]
        if step == len(STEPS):
            break
        row, col = row + STEPS[step, 0], col + STEPS[step, 1]
        assert passable[row, col]
    assert (row, col) == goal_cell


def test_planner_hint_cache_is_bounded_and_matches_expert():
    batch = _synthetic_batch(np.ones((64, 64), bool))
    for goal in ((5.25, 5.25), (20.25, 5.25), (5.25, 20.25)):
        _hint(batch, (30.25, 30.25), goal, 0.0)
    assert len(batch.planner._cache) == 2
    # on the real terrain the hint's descent is the expert's route (one planner implementation)
    env = make("offroad-3ag")
    expert = make_expert(env, ExpertKnobs(), seed=0)
    obs, _ = env.reset(seed=5)
    expert.reset(seed=5)
    batch, size = env.batch, env.terrain.size
    row, col, _ = env.terrain.cells(batch.pos[0])
    for i in range(env.n_agents):
        cell = row[i] * size + col[i]
        step = batch._descent[0, i, cell]
        assert expert.next_cell[i].ravel()[cell] == (row[i] + STEPS[step, 0]) * size + col[i] + STEPS[step, 1]
        hint = obs[f"agent_{i}"][HINT]
        assert np.hypot(*hint[:2]) == pytest.approx(1.0, abs=1e-5) and 0 < hint[2] <= OBS_BOUND


def test_traversability_patch_is_in_the_robot_frame():
    passable = np.ones((64, 64), bool)
    passable[:48, 30:32] = False  # wall at x in [15, 16) m
    batch = _synthetic_batch(passable)
    for heading, blocked in ((0.0, (slice(None), 4)), (np.pi / 2, (0, slice(None))),
                             (-np.pi / 2, (4, slice(None))), (np.pi, (slice(None), 4))):
        start = (14.25, 8.25) if heading in (0.0, np.pi / 2, -np.pi / 2) else (16.75, 8.25)
        obs = batch.reset(0, starts=np.array([[start]]), goals=np.array([[(5.25, 30.25)]]),
                          headings=np.array([[heading]]))
        patch = obs[0, 0, -25:].reshape(5, 5)  # rows: right..left, columns: behind..ahead
        assert (patch[blocked] == 0).all() and patch.sum() == 20, (heading, patch)
