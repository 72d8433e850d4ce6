"""Scripted RWARE team: shortest-path planning over (x, y, heading) with greedy task assignment.

Each free agent takes the nearest requested shelf nobody else has, fetches it, carries it to a goal
(rware delivers it there), brings it back to its slot and drops it. Agents treat the others' cells and
the cells already claimed this step as obstacles, and break standstills with random moves.
"""

from __future__ import annotations

from collections import deque

import numpy as np
from rware.warehouse import _LAYER_SHELFS, Action, Agent, Shelf

from marl_vlcm.envs.experts import ExpertKnobs
from marl_vlcm.envs.rware.env import RwareWorld

NOOP, FORWARD, LEFT, RIGHT, TOGGLE = (a.value for a in Action)
# rware Direction values UP, DOWN, LEFT, RIGHT: forward step and the headings after a turn.
_STEP = ((0, -1), (0, 1), (-1, 0), (1, 0))
_TURN_LEFT = (2, 3, 1, 0)
_TURN_RIGHT = (3, 2, 0, 1)
# Discrete "neighbours" of each action for the action_noise knob.
_NEIGHBOURS = {NOOP: (LEFT, RIGHT), FORWARD: (LEFT, RIGHT), LEFT: (NOOP, FORWARD), RIGHT: (NOOP, FORWARD),
               TOGGLE: (NOOP,)}
_STUCK_STEPS = 3  # standstill length (plus a random 0-2) after which a blocked agent moves randomly


class RwareExpert:
    """Near-optimal RWARE team policy with the paper's suboptimality knobs.

    Args:
        env: the world to act in (read through ``env.warehouse``).
        knobs: suboptimality knobs; all zero gives the best expert.
        seed: seed of the expert's own random generator.
    """

    def __init__(self, env: RwareWorld, knobs: ExpertKnobs, seed: int) -> None:
        self.env, self.knobs = env, knobs
        self.height, self.width = env.grid_shape
        n_cells = self.height * self.width
        self.goals = {y * self.width + x for x, y in env.goals}
        highways = env.warehouse.highways.reshape(-1)
        self.slots = [c for c in range(n_cells) if not highways[c]]
        self.wander_cells = [c for c in range(n_cells) if highways[c] and c not in self.goals]
        self.successors = self._successor_table()
        self.reset(seed)

    def _successor_table(self) -> list[tuple[int, int, int]]:
        """Per state ``cell * 4 + heading``: states after FORWARD (-1 off the map), LEFT, RIGHT."""
        table = []
        for cell in range(self.height * self.width):
            y, x = divmod(cell, self.width)
            for d in range(4):
                nx, ny = x + _STEP[d][0], y + _STEP[d][1]
                forward = (ny * self.width + nx) * 4 + d if 0 <= nx < self.width and 0 <= ny < self.height else -1
                table.append((forward, cell * 4 + _TURN_LEFT[d], cell * 4 + _TURN_RIGHT[d]))
        return table

    def reset(self, seed: int | None = None) -> None:
        """Forget all tasks; call right after ``env.reset``. ``seed`` reseeds the expert's generator."""
        if seed is not None or not hasattr(self, "rng"):
            self.rng = np.random.default_rng(seed)
        n = self.env.n_agents
        self.task: list[Shelf | None] = [None] * n  # shelf each unloaded agent is fetching
        self.home: list[int | None] = [None] * n  # slot a carried shelf came from
        self.wander: list[int | None] = [None] * n  # current aimless target of goal-missing agents
        self.misses_goal = self.rng.random(n) < self.knobs.miss_goal_prob
        self.last_cell = [-1] * n
        self.still = [0] * n
        self.patience = self.rng.integers(_STUCK_STEPS, _STUCK_STEPS + 3, n)

    def act(self) -> dict[str, int]:
        """One action per live agent for the current warehouse state."""
        wh = self.env.warehouse
        cells = [a.y * self.width + a.x for a in wh.agents]
        shelf_at = wh.grid[_LAYER_SHELFS].reshape(-1)
        requested = {id(s) for s in wh.request_queue}
        carried = {id(a.carrying_shelf) for a in wh.agents if a.carrying_shelf is not None}
        claimed: set[int] = set()  # cells agents earlier in this step move into
        actions = {}
        for i, agent in enumerate(wh.agents):
            self.still[i] = self.still[i] + 1 if cells[i] == self.last_cell[i] else 0
            self.last_cell[i] = cells[i]
            targets, toggle, loaded = self._goal_of(i, agent, cells, shelf_at, requested, carried)
            others = {c for j, c in enumerate(cells) if j != i} | claimed
            action = self._plan(i, agent, cells[i], targets, toggle, loaded, others, shelf_at)
            action = self._perturb(i, agent, action, cells, shelf_at)
            if action == FORWARD:
                nxt = self.successors[cells[i] * 4 + agent.dir.value][0]
                if nxt >= 0:
                    claimed.add(nxt // 4)
            actions[self.env.possible_agents[i]] = action
        return actions

    def _goal_of(self, i: int, agent: Agent, cells: list[int], shelf_at: np.ndarray, requested: set[int],
                 carried: set[int]) -> tuple[set[int], bool, bool]:
        """Target cells of agent ``i``, whether to TOGGLE_LOAD on arrival, and whether it is loaded."""
        shelf = agent.carrying_shelf
        wh = self.env.warehouse
        if shelf is not None:
            self.task[i] = None
            if self.home[i] is None:
                self.home[i] = cells[i]
            if id(shelf) in requested:
                if self.misses_goal[i]:
                    if self.wander[i] is None or self.wander[i] == cells[i]:
                        self.wander[i] = int(self.rng.choice(self.wander_cells))
                    return {self.wander[i]}, False, True
                free = {g for g in self.goals if g not in cells[:i] + cells[i + 1:]}
                return free or set(self.goals), False, True
            # Free slots: no standing shelf (the carried one stands on the agent's own cell), not claimed.
            taken = set(cells[:i] + cells[i + 1:]) | {h for j, h in enumerate(self.home) if j != i}
            free = {c for c in self.slots if (shelf_at[c] == 0 or c == cells[i]) and c not in taken}
            return ({self.home[i]} if self.home[i] in free else free), True, True
        self.home[i] = None
        task = self.task[i]
        if task is None or id(task) not in requested or id(task) in carried:
            taken = {id(t) for j, t in enumerate(self.task) if j != i and t is not None}
            options = [s for s in wh.request_queue if id(s) not in carried and id(s) not in taken]
            task = min(options, key=lambda s: abs(s.x - agent.x) + abs(s.y - agent.y), default=None)
            self.task[i] = task
        if task is not None:
            return {task.y * self.width + task.x}, True, False
        # Nothing to fetch: park under a shelf, where no loaded agent can need the cell.
        return {c for c in self.slots if shelf_at[c] > 0 and c not in cells[:i] + cells[i + 1:]}, False, False

    def _plan(self, i: int, agent: Agent, cell: int, targets: set[int], toggle: bool, loaded: bool,
              others: set[int], shelf_at: np.ndarray) -> int:
        """First action of a shortest path to ``targets``, avoiding ``others`` if that is possible.

        A loaded agent cannot pass under standing shelves, and one that misses its goal avoids the goals.
        A blocked agent waits; after a standstill it makes a random move to break deadlocks.
        """
        if cell in targets:
            return TOGGLE if toggle else NOOP
        blocked = shelf_at > 0 if loaded else np.zeros(len(shelf_at), bool)
        if loaded and self.misses_goal[i]:
            blocked[list(self.goals)] = True
        start = cell * 4 + agent.dir.value
        action = self._bfs(start, targets, blocked, others)
        if action is None:  # no way around the others: head for the target and wait behind them
            action = self._bfs(start, targets, blocked, set())
        if self.still[i] > self.patience[i]:
            self.patience[i] = self.rng.integers(_STUCK_STEPS, _STUCK_STEPS + 3)
            return int(self.rng.choice((FORWARD, LEFT, RIGHT)))
        if action is None or action == FORWARD and self.successors[start][0] // 4 in others:
            return NOOP
        return action

    def _bfs(self, start: int, targets: set[int], blocked: np.ndarray, others: set[int]) -> int | None:
        """Breadth-first search over (cell, heading); returns the first action or None if unreachable."""
        seen = {start}
        queue = deque()
        for action, nxt in zip((FORWARD, LEFT, RIGHT), self.successors[start]):
            if nxt >= 0 and not (action == FORWARD and (blocked[nxt // 4] or nxt // 4 in others)):
                seen.add(nxt)
                queue.append((nxt, action))
        while queue:
            state, first = queue.popleft()
            if state // 4 in targets:
                return first
            for k, nxt in enumerate(self.successors[state]):
                if nxt < 0 or nxt in seen or k == 0 and (blocked[nxt // 4] or nxt // 4 in others):
                    continue
                seen.add(nxt)
                queue.append((nxt, first))
        return None

    def _perturb(self, i: int, agent: Agent, action: int, cells: list[int], shelf_at: np.ndarray) -> int:
        """Apply the knobs: collision seeking, neighbour-action noise and uniform random actions."""
        knobs, rng = self.knobs, self.rng
        if knobs.collision_prob and len(cells) > 1 and rng.random() < knobs.collision_prob:
            x, y = agent.x, agent.y
            nearest = min((c for j, c in enumerate(cells) if j != i),
                          key=lambda c: abs(c % self.width - x) + abs(c // self.width - y))
            blocked = shelf_at > 0 if agent.carrying_shelf is not None else np.zeros(len(shelf_at), bool)
            blocked[nearest] = False
            action = self._bfs(cells[i] * 4 + agent.dir.value, {nearest}, blocked, set()) or action
        if knobs.action_noise and rng.random() < min(knobs.action_noise, 1.0):
            action = int(rng.choice(_NEIGHBOURS[action]))
        if knobs.epsilon and rng.random() < knobs.epsilon:
            action = int(rng.integers(len(Action)))
        return action
