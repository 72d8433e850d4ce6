"""Scripted offroad team: weighted-Dijkstra global paths, ORCA local avoidance, unicycle tracking.

As in the paper, an offline planner (weighted Dijkstra on the traversability cost map, one distance
field per goal) gives each robot a route and ORCA (RVO2 through ``pyrvo``) resolves robot-robot
conflicts online. Because the expert knows every robot's next command it also brakes any command
that would make two robots touch or enter untraversable ground, so with zero knobs it is
collision-free by construction; the knobs then corrupt its output.

The expert obeys the world's constraint (``ExpertKnobs.obey_constraint``, the default) by planning on the
constrained cost (rough ground weighted as the reward weighs it; a surcharge on the cells of a keep-out half)
and, under ``stay_close``, by holding back a robot that would leave the range of every other robot. Blind
to it, it drives exactly as in the same world without a constraint, so the same states then carry
different returns under the different prompts of one world.
"""

from __future__ import annotations

import numpy as np
import pyrvo
from scipy.sparse import csgraph

from marl_vlcm.envs.experts import ExpertKnobs
from marl_vlcm.envs.offroad.constraints import STAY_CLOSE_M, check_constraint, keep_out_mask
from marl_vlcm.envs.offroad.env import DISCRETE_ACTIONS, OffroadWorld
from marl_vlcm.envs.offroad.terrain import descent, edge_cells, grid_graph, plan_cost
from marl_vlcm.envs.offroad.world import wrap_angle

LOOKAHEAD = 4  # path cells between a robot and its carrot point
SPEED_FRACTION = 0.75  # preferred speed as a share of v_max
TURN_GAIN = 2.5  # rad/s of turn rate per rad of heading error
ALIGN_COS = 0.5  # drive only when the heading error is below 60 degrees
ORCA_MARGIN = 0.25  # metres added to the robot radius inside ORCA
ORCA_HORIZON = 3.0  # seconds
ORCA_NOISE = 0.1  # m/s of preferred-velocity noise that breaks symmetric deadlocks
BRAKE_MARGIN = 0.05  # metres of clearance the safety brake keeps between robots
RAM_STEPS = 15  # a collision attempt lasts up to this many steps (3 s, long enough to reach a robot) ...
PARKED_COST = 50.0  # extra cost of cells next to a robot parked on its goal
DECOY_MIN_M = 4.0  # a robot that misses its goal heads to a point at least this far from it
DECOY_KEEPOUT_M = 1.2  # ... along a route that keeps this far from the goal (beyond the tolerance)
KEEP_OUT_PLAN_COST = 10.0  # planner surcharge per cell of a keep-out half, for the obeying expert
HOLD_MARGIN = 0.9  # under stay_close an obeying robot keeps within this share of STAY_CLOSE_M of another one ...
HOLD_STEPS = 25  # ... waiting at most this many steps in a row (5 s) for the others before it drives on


class OffroadExpert:
    """Team expert for an :class:`OffroadWorld`; ``reset`` after every ``env.reset``, then ``act``."""

    def __init__(self, env: OffroadWorld, knobs: ExpertKnobs, seed: int) -> None:
        self.env = env
        self.knobs = knobs
        self.rng = np.random.default_rng(seed)
        cfg = env.config
        terrain = env.terrain
        self.size = terrain.size
        self.passable = np.asarray(terrain.passable)
        self.clear = self.passable & ~edge_cells(self.passable)
        self.constraint = cfg.constraint if knobs.obey_constraint else "none"
        kind = check_constraint(self.constraint).kind
        # blind (or without a constraint): the unconstrained cost map, the observations' planner hint's
        self.cost = plan_cost(terrain, cfg.rough_weight if kind == "avoid_rough" else cfg.traversability_weight)
        self.v_pref = SPEED_FRACTION * cfg.v_max
        grid_v, grid_w = np.unique(DISCRETE_ACTIONS[:, 0]), np.unique(DISCRETE_ACTIONS[:, 1])
        iv = np.searchsorted(grid_v, DISCRETE_ACTIONS[:, 0])
        iw = np.searchsorted(grid_w, DISCRETE_ACTIONS[:, 1])
        grid_dist = np.abs(iv[:, None] - iv[None]) + np.abs(iw[:, None] - iw[None])
        self._neighbours = [np.flatnonzero(row == 1) for row in grid_dist]
        self.centres = (np.indices((self.size, self.size))[::-1].transpose(1, 2, 0) + 0.5) * cfg.cell_size
        if kind == "keep_out":
            side = self.constraint.removeprefix("keep_out_")
            self.cost = self.cost + KEEP_OUT_PLAN_COST * keep_out_mask(self.centres, side, cfg.extent)

    def reset(self, seed: int | None = None) -> None:
        """Plan for the episode the env has just started; ``seed`` re-seeds the knob randomness."""
        if seed is not None:
            self.rng = np.random.default_rng(seed)
        cfg = self.env.config
        self.targets = self.env.batch.goal[0].copy()
        self.missing = self.rng.random(cfg.n_agents) < self.knobs.miss_goal_prob
        self.ram_left = np.zeros(cfg.n_agents, np.int64)
        self.held = np.zeros(cfg.n_agents, np.int64)
        for i in np.flatnonzero(self.missing):
            self.targets[i] = self._decoy(self.env.batch.goal[0, i])
        self._plan(np.zeros(cfg.n_agents, bool))
        self.sim = pyrvo.RVOSimulator(cfg.dt, 4 * ORCA_HORIZON * cfg.v_max, max(cfg.n_agents - 1, 1),
                                      ORCA_HORIZON, ORCA_HORIZON, cfg.robot_radius + ORCA_MARGIN, self.v_pref)
        for position in self.env.batch.pos[0]:
            self.sim.add_agent(tuple(position))

    def _cell_index(self, positions: np.ndarray) -> np.ndarray:
        row, col, _ = self.env.terrain.cells(positions)
        return row * self.size + col

    def _decoy(self, goal: np.ndarray) -> np.ndarray:
        """A random safe point far from ``goal``, for a robot that is to miss it."""
        far = np.linalg.norm(self.centres - goal, axis=-1) >= DECOY_MIN_M
        candidates = np.argwhere(np.asarray(self.env.terrain.safe) & far)
        row, col = candidates[self.rng.integers(len(candidates))]
        return self.centres[row, col]

    def _plan(self, parked: np.ndarray) -> None:
        """Distance fields to every target; cells near parked robots cost extra so routes pass around them.

        Robots that miss their goal plan on a graph without the cells near that goal.
        """
        cfg, goals = self.env.config, self.env.batch.goal[0]
        self.parked = parked.copy()
        cost = self.cost.copy()
        reach = 2 * cfg.robot_radius + ORCA_MARGIN + cfg.cell_size
        for position in self.env.batch.pos[0][parked]:
            cost += PARKED_COST * (np.linalg.norm(self.centres - position, axis=-1) < reach)
        graph = grid_graph(cost, ~self.passable, cfg.cell_size)
        sources = self._cell_index(self.targets)
        fields = np.zeros((cfg.n_agents, self.size, self.size))
        plain = np.flatnonzero(~self.missing)
        if len(plain):
            fields[plain] = csgraph.dijkstra(graph, indices=sources[plain]).reshape(-1, self.size, self.size)
        for i in np.flatnonzero(self.missing):
            keepout = np.linalg.norm(self.centres - goals[i], axis=-1) < cfg.goal_tolerance + DECOY_KEEPOUT_M
            detour = grid_graph(cost, ~self.passable | keepout, cfg.cell_size)
            fields[i] = csgraph.dijkstra(detour, indices=sources[i]).reshape(self.size, self.size)
        self.next_cell = descent(fields)

    def _carrot(self, agent: int, position: np.ndarray) -> np.ndarray:
        """Farthest point up to ``LOOKAHEAD`` cells along the path that is reachable in a straight line."""
        cfg = self.env.config
        flat = self.next_cell[agent].ravel()
        chain = [int(self._cell_index(position))]
        for _ in range(LOOKAHEAD):
            chain.append(int(flat[chain[-1]]))
        goal_cell = int(self._cell_index(self.targets[agent]))
        points = (np.stack([np.array(chain) % self.size, np.array(chain) // self.size], 1) + 0.5) * cfg.cell_size
        for k in range(LOOKAHEAD, 0, -1):
            point = self.targets[agent] if chain[k] == goal_cell else points[k]
            samples = position + (point - position) * np.linspace(0, 1, 8)[:, None]
            cells = self._cell_index(samples)
            if np.all(self.clear.ravel()[cells] | np.isin(cells, chain[:k + 1])):
                return point
        return self.targets[agent] if chain[1] == goal_cell else points[1]

    def _unicycle(self, velocity: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Normalised ``(v, w)`` tracking world-frame velocities ``(n, 2)`` with a turn-then-drive law."""
        cfg = self.env.config
        speed = np.linalg.norm(velocity, axis=-1)
        error = wrap_angle(np.arctan2(velocity[:, 1], velocity[:, 0]) - heading)
        moving = speed > 1e-3
        v = np.where(moving & (np.cos(error) > ALIGN_COS), speed * np.cos(error), 0.0)
        w = np.where(moving, np.clip(TURN_GAIN * error, -cfg.w_max, cfg.w_max), 0.0)
        return np.stack([np.clip(v / cfg.v_max, -1, 1), w / cfg.w_max], -1)

    def _brake(self, commands: np.ndarray) -> np.ndarray:
        """Zero the speed of every command that would enter untraversable ground or touch a robot."""
        cfg, batch = self.env.config, self.env.batch
        pos, heading = batch.pos[0], batch.heading[0]
        commands = commands.copy()
        for _ in range(cfg.n_agents + 1):
            mid = heading + 0.5 * commands[:, 1] * cfg.w_max * cfg.dt
            step = (commands[:, 0] * cfg.v_max * cfg.dt)[:, None] * np.stack([np.cos(mid), np.sin(mid)], -1)
            nxt = pos + step
            row, col, inside = self.env.terrain.cells(nxt)
            unsafe = ~(inside & self.passable[row, col])
            gap = np.linalg.norm(nxt[:, None] - nxt[None], axis=-1) + np.eye(cfg.n_agents) * 1e9
            unsafe |= (gap < 2 * cfg.robot_radius + BRAKE_MARGIN).any(1)
            unsafe &= commands[:, 0] != 0
            if not unsafe.any():
                break
            commands[unsafe, 0] = 0.0
        return commands

    def _discretise(self, commands: np.ndarray) -> np.ndarray:
        """Index of the nearest discrete action to each normalised command."""
        return np.square(commands[:, None] - DISCRETE_ACTIONS[None]).sum(-1).argmin(1)

    def act(self) -> dict[str, np.ndarray | int]:
        """Commands for the live agents (normalised ``(v, w)`` or discrete indices)."""
        if not self.env.agents:
            return {}
        cfg, batch = self.env.config, self.env.batch
        n = cfg.n_agents
        pos, heading, reached = batch.pos[0], batch.heading[0], batch.reached[0]
        if (reached != self.parked).any():
            self._plan(reached)
        velocity = batch.vel[0, :, :1] * np.stack([np.cos(heading), np.sin(heading)], -1)
        preferred = np.zeros((n, 2))
        for i in range(n):
            remaining = np.linalg.norm(self.targets[i] - pos[i])
            if reached[i] or remaining < cfg.goal_tolerance / 2:
                continue
            direction = self._carrot(i, pos[i]) - pos[i]
            speed = min(self.v_pref, remaining)
            preferred[i] = direction / max(np.linalg.norm(direction), 1e-9) * speed
            preferred[i] += self.rng.normal(0.0, ORCA_NOISE, 2)
        for i in range(n):
            self.sim.set_agent_position(i, tuple(pos[i]))
            self.sim.set_agent_velocity(i, tuple(velocity[i]))
            self.sim.set_agent_pref_velocity(i, tuple(preferred[i]))
        self.sim.do_step()
        safe_velocity = np.array([self.sim.get_agent_velocity(i).to_tuple() for i in range(n)])
        safe_velocity[np.linalg.norm(preferred, axis=-1) == 0] = 0.0
        commands = self._brake(self._unicycle(safe_velocity, heading))
        if cfg.action_type == "discrete":
            commands = self._brake(DISCRETE_ACTIONS[self._discretise(commands)])
        if self.constraint == "stay_close":
            commands = self._hold_together(commands, pos, heading, reached)
        commands = self._ram(commands, pos, heading)
        if cfg.action_type == "discrete":
            actions = self._perturb_discrete(self._discretise(commands))
            return {agent: int(actions[i]) for i, agent in enumerate(self.env.agents)}
        actions = self._perturb_continuous(commands).astype(np.float32)
        return {agent: actions[i] for i, agent in enumerate(self.env.agents)}

    def _hold_together(self, commands: np.ndarray, pos: np.ndarray, heading: np.ndarray,
                       reached: np.ndarray) -> np.ndarray:
        """Obeying ``stay_close``: a driving robot within ``HOLD_MARGIN * STAY_CLOSE_M`` of another one whose
        command would take it beyond that range stops, for at most ``HOLD_STEPS`` steps in a row."""
        cfg, n = self.env.config, len(commands)
        mid = heading + 0.5 * commands[:, 1] * cfg.w_max * cfg.dt
        nxt = pos + (commands[:, 0] * cfg.v_max * cfg.dt)[:, None] * np.stack([np.cos(mid), np.sin(mid)], -1)
        reach = HOLD_MARGIN * STAY_CLOSE_M
        now = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        after = np.linalg.norm(nxt[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        wants = (now.min(1) <= reach) & (after.min(1) > reach) & (commands[:, 0] != 0) & ~reached
        hold = wants & (self.held < HOLD_STEPS)
        self.held = np.where(wants, self.held + 1, 0)
        commands = commands.copy()
        commands[hold, 0] = 0.0
        return commands

    def _ram(self, commands: np.ndarray, pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
        """Collision knob: with probability ``collision_prob`` per step a robot starts steering at full
        speed toward the nearest other robot, for ``RAM_STEPS`` steps or until it hits one."""
        n = len(commands)
        if n < 2 or self.knobs.collision_prob <= 0:
            return commands
        start = (self.ram_left == 0) & (self.rng.random(n) < self.knobs.collision_prob)
        self.ram_left[start] = RAM_STEPS
        self.ram_left[self.env.batch.robot_hits[0]] = 0  # ... or until the first hit
        ramming = self.ram_left > 0
        self.ram_left -= ramming
        gap = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(n) * 1e9
        toward = pos[gap.argmin(1)] - pos
        full = toward / np.maximum(np.linalg.norm(toward, axis=-1, keepdims=True), 1e-9) * self.env.config.v_max
        return np.where(ramming[:, None], self._unicycle(full, heading), commands)

    def _perturb_continuous(self, commands: np.ndarray) -> np.ndarray:
        """Gaussian command noise, then uniformly random commands with probability ``epsilon``."""
        if self.knobs.action_noise > 0:
            commands = np.clip(commands + self.rng.normal(0.0, self.knobs.action_noise, commands.shape), -1, 1)
        if self.knobs.epsilon > 0:
            random = self.rng.random(len(commands)) < self.knobs.epsilon
            commands = np.where(random[:, None], self.rng.uniform(-1, 1, commands.shape), commands)
        return commands

    def _perturb_discrete(self, actions: np.ndarray) -> np.ndarray:
        """Neighbouring actions with probability ``action_noise``, then random ones with ``epsilon``."""
        if self.knobs.action_noise > 0:
            swap = self.rng.random(len(actions)) < self.knobs.action_noise
            actions = np.array([self.rng.choice(self._neighbours[a]) if s else a for a, s in zip(actions, swap)])
        if self.knobs.epsilon > 0:
            random = self.rng.random(len(actions)) < self.knobs.epsilon
            actions = np.where(random, self.rng.integers(len(DISCRETE_ACTIONS), size=len(actions)), actions)
        return actions
