"""Vectorised simulator: ``B`` offroad worlds of ``n`` Jackal-like unicycle robots sharing one terrain.

Every step of all worlds is one set of numpy operations on ``(B, n, ...)`` arrays, so batched rollouts
cost little more than a single world. World ``b`` reset with ``seed`` is seeded with ``seed + b``, so
it equals a single world reset with that seed.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.constraints import TERM_NAMES, constraint_terms
from marl_vlcm.envs.offroad.terrain import STEPS, Terrain, cost_to_go, make_terrain

PATCH = 5  # side in cells of the robot-frame traversability patch in each observation
PATCH_HEADINGS = 32  # the patch is rotated into the robot frame at this many discrete headings
HINT_SCALE = 5.0  # the observed cost-to-go is divided by this many map sides (then clipped to OBS_BOUND)
OBS_BOUND = 1.5  # every observation entry lies in [-OBS_BOUND, OBS_BOUND]
SEPARATION_M = 2.0  # least distance between any two starts / goals of different robots
MIN_TRAVEL_FRACTION = 0.4  # start-goal distance of at least this share of the map side
# reward terms: the base ones, then "constraint", the term of the world's own constraint (zero for "none")
BASE_COMPONENTS = ("progress", "traversability", "collision", "goal")
COMPONENTS = BASE_COMPONENTS + ("constraint",)
_SAMPLE_TRIES = 64


def terrain_of(config: OffroadConfig) -> Terrain:
    """The (cached) terrain a config describes."""
    return make_terrain(config.terrain_seed, config.map_size, config.cell_size, config.roll_limit_deg,
                        config.pitch_limit_deg, config.friction)


def wrap_angle(angle: np.ndarray) -> np.ndarray:
    """Angles wrapped into ``[-pi, pi)``."""
    return (angle + np.pi) % (2 * np.pi) - np.pi


class OffroadBatch:
    """``n_worlds`` independent episodes stepped together.

    Attributes (``B = n_worlds``, ``n = n_agents``):
        pos: ``(B, n, 2)`` metric ``(x, y)`` positions, origin at the map's lower-left corner.
        heading: ``(B, n)`` radians, 0 along +x.
        vel: ``(B, n, 2)`` executed ``(v, w)`` of the last step.
        goal: ``(B, n, 2)`` goal positions.
        reached: ``(B, n)`` whether each robot has reached its goal (it stops there).
        t: ``(B,)`` steps taken; ``done``: ``(B,)`` episode over.
        trails: ``(max_steps + 1, B, n, 2)`` positions since the start; world ``b`` holds ``t[b] + 1``.
        robot_hits, terrain_hits: ``(B, n)`` collisions of the last step.
        constraint_terms: the ``(B, n)`` reward term of every constraint of ``TERM_NAMES`` in the last step
            (whichever constraint the world has), so a trajectory's return under any prompt is exact.
    """

    def __init__(self, config: OffroadConfig, n_worlds: int = 1) -> None:
        self.config = config
        self.n_worlds = n_worlds
        self.n_agents = n = config.n_agents
        self.terrain = terrain_of(config)
        self._safe_cells = np.argwhere(self.terrain.safe)
        self._others = (np.arange(n)[:, None] + np.arange(1, n)[None, :]) % n
        half = PATCH // 2
        dr, dc = np.meshgrid(np.arange(-half, half + 1), np.arange(-half, half + 1), indexing="ij")
        # robot-frame patch (x forward = column offset, y left = row offset) rotated by each of
        # PATCH_HEADINGS headings and rounded to whole cells: (headings, PATCH^2) row / column offsets
        angle = 2 * np.pi * np.arange(PATCH_HEADINGS)[:, None] / PATCH_HEADINGS
        fwd, left = dc.ravel()[None], dr.ravel()[None]
        self._patch_rows = np.rint(np.sin(angle) * fwd + np.cos(angle) * left).astype(np.int64)
        self._patch_cols = np.rint(np.cos(angle) * fwd - np.sin(angle) * left).astype(np.int64)
        # global-planner hint: weighted-Dijkstra cost-to-go of each robot's goal (shared LRU cache of fields),
        # on the unconstrained cost map so that the hint never carries the constraint
        self.planner = cost_to_go(self.terrain, config.traversability_weight)
        cells = self.terrain.size ** 2
        self._ctg = np.full((n_worlds, n, cells), np.inf, np.float32)
        self._descent = np.full((n_worlds, n, cells), len(STEPS), np.int8)
        unit = STEPS[:, ::-1] / np.hypot(STEPS[:, 0], STEPS[:, 1])[:, None]  # (d_row, d_col) -> (x, y)
        self._step_dirs = np.concatenate([unit, np.zeros((1, 2))])
        layout = config.observation_layout()
        self.obs_dim = layout.own + layout.others(n) + PATCH * PATCH
        self.state_dim = 9 * n + 1
        shape = (n_worlds, n)
        self.pos = np.zeros(shape + (2,))
        self.heading = np.zeros(shape)
        self.vel = np.zeros(shape + (2,))
        self.goal = np.zeros(shape + (2,))
        self.reached = np.zeros(shape, bool)
        self.robot_hits = np.zeros(shape, bool)
        self.terrain_hits = np.zeros(shape, bool)
        self.t = np.zeros(n_worlds, np.int64)
        self.done = np.zeros(n_worlds, bool)
        self.trails = np.zeros((config.max_steps + 1,) + shape + (2,), np.float32)
        self.constraint_terms = {name: np.zeros(shape) for name in TERM_NAMES}

    def reset(self, seed: int | Sequence[int] | None = None, starts: np.ndarray | None = None,
              goals: np.ndarray | None = None, headings: np.ndarray | None = None,
              mask: np.ndarray | None = None) -> np.ndarray:
        """Start new episodes; returns the ``(B, n, obs_dim)`` observations of all worlds.

        Args:
            seed: an int (world ``b`` gets ``seed + b``), one seed per world, or ``None`` (fresh entropy).
            starts, goals, headings: optional ``(B, n, 2)`` / ``(B, n, 2)`` / ``(B, n)`` overrides of the
                sampled values, for scripted scenarios.
            mask: optional ``(B,)`` bools; only the worlds where it is True are reset (the others keep
                their episodes, and their entries of ``seed`` and the overrides are ignored).
        """
        if seed is None:
            seeds = list(np.random.SeedSequence().generate_state(self.n_worlds))
        elif isinstance(seed, (int, np.integer)):
            seeds = [int(seed) + b for b in range(self.n_worlds)]
        else:
            seeds = list(seed)
            if len(seeds) != self.n_worlds:
                raise ValueError(f"got {len(seeds)} seeds for {self.n_worlds} worlds")
        if mask is None:
            worlds = np.arange(self.n_worlds)
        else:
            mask = np.asarray(mask, bool).reshape(-1)
            if mask.shape != (self.n_worlds,):
                raise ValueError(f"got a mask of {mask.size} entries for {self.n_worlds} worlds")
            worlds = np.flatnonzero(mask)
        for b in worlds:
            rng = np.random.default_rng(int(seeds[b]))
            self.pos[b], self.goal[b] = self._sample_starts_goals(rng)
            self.heading[b] = rng.uniform(-np.pi, np.pi, self.n_agents)
        for array, override in ((self.pos, starts), (self.goal, goals), (self.heading, headings)):
            if override is not None:
                array[worlds] = np.broadcast_to(np.asarray(override, float), array.shape)[worlds]
        self.heading[worlds] = wrap_angle(self.heading[worlds])
        self.vel[worlds] = 0.0
        self.reached[worlds] = False
        self.robot_hits[worlds] = False
        self.terrain_hits[worlds] = False
        self.t[worlds] = 0
        self.done[worlds] = False
        self.trails[0, worlds] = self.pos[worlds]
        if len(worlds):
            row, col, _ = self.terrain.cells(self.goal[worlds])
            value, step = self.planner.hints((row * self.terrain.size + col).ravel())
            self._ctg[worlds] = value.reshape(len(worlds), self.n_agents, -1)
            self._descent[worlds] = step.reshape(len(worlds), self.n_agents, -1)
        return self.observations()

    def _sample_starts_goals(self, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """Starts and goals on safe ground, pairwise separated, each goal far from its start."""
        cell = self.config.cell_size
        min_travel = MIN_TRAVEL_FRACTION * self.config.extent
        starts, goals = [], []
        while len(starts) < self.n_agents:
            cells = self._safe_cells[rng.integers(len(self._safe_cells), size=(_SAMPLE_TRIES, 2))]
            points = (cells[..., ::-1] + rng.uniform(0.25, 0.75, cells.shape)) * cell  # (tries, 2, xy)
            ok = np.linalg.norm(points[:, 0] - points[:, 1], axis=-1) >= min_travel
            for placed in starts + goals:
                ok &= (np.linalg.norm(points - placed, axis=-1) >= SEPARATION_M).all(-1)
            if ok.any():
                start, goal = points[np.argmax(ok)]
                starts.append(start)
                goals.append(goal)
            else:
                min_travel *= 0.9
        return np.array(starts), np.array(goals)

    def _traversability_at(self, positions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Traversability of the cells under ``positions`` and whether they are passable and on the map."""
        row, col, inside = self.terrain.cells(positions)
        return self.terrain.traversability[row, col], inside & self.terrain.passable[row, col]

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                  dict[str, np.ndarray]]:
        """Advance every running world by one control period.

        Args:
            actions: ``(B, n, 2)`` normalised ``(v, w)`` commands, clipped to ``[-1, 1]``.

        Returns:
            ``(obs, rewards (B, n), terminated (B,), truncated (B,), components)`` where ``components``
            maps each name of ``COMPONENTS`` to its ``(B, n)`` reward term (``rewards`` is their sum; the
            terms of every constraint are in ``constraint_terms``). Finished worlds do not move.
        """
        cfg = self.config
        active = ~self.reached & ~self.done[:, None]
        cmd = np.clip(np.asarray(actions, float), -1.0, 1.0)
        v = cmd[..., 0] * cfg.v_max * active
        w = cmd[..., 1] * cfg.w_max * active
        mid = self.heading + 0.5 * w * cfg.dt
        proposed = self.pos + (v * cfg.dt)[..., None] * np.stack([np.cos(mid), np.sin(mid)], -1)
        moved = v != 0
        robot_hits = active & self._overlaps(proposed)
        proposed = np.where(robot_hits[..., None], self._slide(proposed), proposed)
        _, passable = self._traversability_at(proposed)
        terrain_hits = moved & ~passable
        new = np.where(terrain_hits[..., None], self._slide_along_terrain(proposed), proposed)
        moved &= ~terrain_hits | np.any(new != self.pos, -1)
        for _ in range(self.n_agents):  # movers in contact fall back to their (collision-free) old pose
            revert = moved & self._overlaps(new)
            if not revert.any():
                break
            new = np.where(revert[..., None], self.pos, new)
            moved &= ~revert

        dist_old = np.linalg.norm(self.goal - self.pos, axis=-1)
        dist_new = np.linalg.norm(self.goal - new, axis=-1)
        trav, _ = self._traversability_at(new)
        arrived = active & (dist_new < cfg.goal_tolerance)
        components = {
            "progress": cfg.progress_weight * (dist_old - dist_new) * active,
            "traversability": -cfg.traversability_weight * (1.0 - trav) * cfg.dt * active,
            "collision": np.where(robot_hits | terrain_hits, -cfg.collision_penalty, 0.0),
            "goal": cfg.goal_bonus * arrived,
        }
        rewards = sum(components.values())
        self.constraint_terms = constraint_terms(new, trav, active, cfg.traversability_weight, cfg.dt, cfg.extent)
        components["constraint"] = self.constraint_terms.get(cfg.constraint, np.zeros_like(rewards))
        rewards = rewards + components["constraint"] if cfg.constraint != "none" else rewards

        self.pos = new
        self.heading = wrap_angle(self.heading + w * cfg.dt)
        self.vel = np.stack([np.where(moved, v, 0.0), w], -1)
        self.reached |= arrived
        self.vel[self.reached] = 0.0
        self.robot_hits, self.terrain_hits = robot_hits, terrain_hits
        running = ~self.done
        self.t += running
        self.trails[self.t, np.arange(self.n_worlds)] = self.pos
        terminated = running & self.reached.all(-1)
        truncated = running & ~terminated & (self.t >= cfg.max_steps)
        self.done |= terminated | truncated
        return self.observations(), rewards, terminated, truncated, components

    def _slide(self, proposed: np.ndarray) -> np.ndarray:
        """Proposed positions with each robot's displacement stripped of its part towards the robot nearest
        to its proposed position (at that robot's current pose): robots in contact slide past one another
        instead of stopping dead, so head-on meetings do not freeze into deadlocks."""
        step = proposed - self.pos
        gap = proposed[:, :, None, :] - self.pos[:, None, :, :]  # (B, n, n, 2): from others' poses
        dist = np.linalg.norm(gap, axis=-1)
        dist[:, np.arange(self.n_agents), np.arange(self.n_agents)] = np.inf
        nearest = dist.argmin(-1)
        normal = np.take_along_axis(self.pos[:, None, :, :] - self.pos[:, :, None, :],
                                    nearest[..., None, None], axis=2)[:, :, 0]  # towards the nearest one
        normal /= np.maximum(np.linalg.norm(normal, axis=-1, keepdims=True), 1e-9)
        towards = np.maximum((step * normal).sum(-1, keepdims=True), 0.0)
        return self.pos + step - towards * normal

    def _slide_along_terrain(self, proposed: np.ndarray) -> np.ndarray:
        """Where robots whose proposed pose is untraversable end up: the move along the x or the y axis
        alone when that one is passable (the longer of the two when both are), else their old pose. So a
        robot pushing into an obstacle slides along its edge instead of sticking to it."""
        step = proposed - self.pos
        along_x = self.pos + step * np.array([1.0, 0.0])
        along_y = self.pos + step * np.array([0.0, 1.0])
        ok_x, ok_y = self._traversability_at(along_x)[1], self._traversability_at(along_y)[1]
        prefer_x = ok_x & (~ok_y | (np.abs(step[..., 0]) >= np.abs(step[..., 1])))
        out = np.where(ok_y[..., None], along_y, self.pos)
        return np.where(prefer_x[..., None], along_x, out)

    def _overlaps(self, positions: np.ndarray) -> np.ndarray:
        """``(B, n)``: whether each robot is closer than two radii to another one."""
        diff = positions[:, :, None, :] - positions[:, None, :, :]
        close = np.square(diff).sum(-1) < (2 * self.config.robot_radius) ** 2
        close[:, np.arange(self.n_agents), np.arange(self.n_agents)] = False
        return close.any(-1)

    def _to_robot_frame(self, vectors: np.ndarray) -> np.ndarray:
        """Rotate world-frame ``(B, n, ..., 2)`` vectors into each robot's frame (x forward, y left)."""
        cos = np.cos(self.heading).reshape(self.heading.shape + (1,) * (vectors.ndim - 3))
        sin = np.sin(self.heading).reshape(cos.shape)
        x, y = vectors[..., 0], vectors[..., 1]
        return np.stack([cos * x + sin * y, cos * y - sin * x], -1)

    def observations(self) -> np.ndarray:
        """``(B, n, obs_dim)`` float32: own pose and velocity, goal in the robot frame, the global planner's
        hint (see :meth:`planner_hint`; only with ``config.planner_hint``), the other robots relative to it
        (positions and velocities, in the robot frame) and a local traversability patch in the robot frame
        (``PATCH x PATCH`` cells around the robot's cell, rows to its right..left, columns behind..ahead of it,
        rotated by the heading rounded to ``PATCH_HEADINGS`` steps; zero off the map)."""
        cfg = self.config
        size = cfg.extent
        velocity = self.vel[..., :1] * np.stack([np.cos(self.heading), np.sin(self.heading)], -1)
        to_goal = self.goal - self.pos
        own = [self.pos / size, np.cos(self.heading)[..., None], np.sin(self.heading)[..., None],
               self.vel[..., :1] / cfg.v_max, self.vel[..., 1:] / cfg.w_max,
               self._to_robot_frame(to_goal) / size,
               np.linalg.norm(to_goal, axis=-1, keepdims=True) / size, self.reached[..., None]]
        if cfg.planner_hint:
            own.append(self.planner_hint())
        rel_pos = self._to_robot_frame(self.pos[:, self._others] - self.pos[:, :, None]) / size
        rel_vel = self._to_robot_frame(velocity[:, self._others] - velocity[:, :, None]) / (2 * cfg.v_max)
        others = np.concatenate([rel_pos, rel_vel], -1).reshape(self.n_worlds, self.n_agents, -1)
        row, col, _ = self.terrain.cells(self.pos)
        turn = np.rint(self.heading * (PATCH_HEADINGS / (2 * np.pi))).astype(np.int64) % PATCH_HEADINGS
        rows = row[..., None] + self._patch_rows[turn]
        cols = col[..., None] + self._patch_cols[turn]
        on_map = (rows >= 0) & (rows < self.terrain.size) & (cols >= 0) & (cols < self.terrain.size)
        patch = self.terrain.traversability[np.clip(rows, 0, self.terrain.size - 1),
                                            np.clip(cols, 0, self.terrain.size - 1)] * on_map
        return np.concatenate(own + [others, patch], -1).astype(np.float32)

    def planner_hint(self) -> np.ndarray:
        """``(B, n, 3)``: the global planner's guidance at each robot's cell, from the weighted-Dijkstra
        cost-to-go field of its goal on the unconstrained cost map (the blind expert's, so it never carries
        the constraint): the unit direction toward the cell's lowest 8-neighbour as ``(cos, sin)`` of its
        angle to the heading (toward the goal itself in the goal cell), then the cost-to-go over
        ``HINT_SCALE`` map sides, clipped to ``OBS_BOUND``."""
        row, col, _ = self.terrain.cells(self.pos)
        cell = (row * self.terrain.size + col)[..., None]
        value = np.take_along_axis(self._ctg, cell, -1)[..., 0]
        step = np.take_along_axis(self._descent, cell, -1)[..., 0]
        direction = self._step_dirs[step]
        to_goal = self.goal - self.pos
        at_min = (step == len(STEPS))[..., None]
        direction = np.where(at_min, to_goal / np.maximum(np.linalg.norm(to_goal, axis=-1, keepdims=True), 1e-9),
                             direction)
        value = np.minimum(value / (HINT_SCALE * self.config.extent), OBS_BOUND)
        return np.concatenate([self._to_robot_frame(direction), value[..., None]], -1)

    def state(self) -> np.ndarray:
        """``(B, 9 n + 1)`` float32: per robot pose, heading (cos, sin), ``(v, w)``, goal, reached; then
        the elapsed fraction of the episode."""
        cfg = self.config
        per_agent = np.concatenate([self.pos / cfg.extent, np.cos(self.heading)[..., None],
                                    np.sin(self.heading)[..., None], self.vel[..., :1] / cfg.v_max,
                                    self.vel[..., 1:] / cfg.w_max, self.goal / cfg.extent,
                                    self.reached[..., None]], -1)
        elapsed = (self.t / cfg.max_steps)[:, None]
        return np.concatenate([per_agent.reshape(self.n_worlds, -1), elapsed], -1).astype(np.float32)
