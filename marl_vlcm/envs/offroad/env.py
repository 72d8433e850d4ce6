"""PettingZoo world: Jackal-like robots driving to their goals across procedurally generated offroad terrain."""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np

from marl_vlcm.envs.base import MultiAgentWorld, distance_adjacency, number_word
from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.constraints import TERM_NAMES, clause
from marl_vlcm.envs.offroad.render import COLOUR_NAMES, BevRenderer
from marl_vlcm.envs.offroad.world import COMPONENTS, OBS_BOUND, OffroadBatch

# Normalised (v, w) of the discrete actions: stop/slow/full speed times five turn rates.
DISCRETE_ACTIONS = np.array([(v, w) for v in (0.0, 0.5, 1.0) for w in (-1.0, -0.5, 0.0, 0.5, 1.0)])
_COMPASS = (("south-west", "south", "south-east"), ("west", "centre", "east"),
            ("north-west", "north", "north-east"))


class OffroadWorld(MultiAgentWorld):
    """Go-to-goal for ``n`` robots on a traversability map, over a single-world :class:`OffroadBatch`.

    Each robot gets a dense reward (progress, traversability cost, collision penalty, goal bonus, and the
    term of the world's constraint; the terms are in ``infos[agent]["reward_components"]``, the term every
    constraint would give in ``infos[agent]["constraint_terms"]``, the team reward, their mean over robots,
    in ``infos[agent]["team_reward"]``; ``reached_goal`` says whether the robot has arrived, and
    ``robot_collision`` / ``terrain_collision`` whether it collided in this step). ``reset(options=...)``
    accepts ``starts``, ``goals`` (``(n, 2)`` metres) and ``headings`` (``(n,)`` radians) to script a
    scenario.
    """

    metadata = {"render_modes": ["rgb_array"], "name": "offroad_v0", "is_parallelizable": True}

    def __init__(self, config: OffroadConfig | None = None) -> None:
        self.config = config or OffroadConfig()
        self.batch = OffroadBatch(self.config, n_worlds=1)
        self.terrain = self.batch.terrain
        self.resolution = self.config.resolution
        self.possible_agents = [f"agent_{i}" for i in range(self.config.n_agents)]
        self.agents: list[str] = []
        obs_space = gymnasium.spaces.Box(-OBS_BOUND, OBS_BOUND, (self.batch.obs_dim,), np.float32)
        self.observation_spaces = {agent: obs_space for agent in self.possible_agents}
        self.action_spaces = {agent: self._make_action_space() for agent in self.possible_agents}
        self.state_space = gymnasium.spaces.Box(-OBS_BOUND, OBS_BOUND, (self.batch.state_dim,), np.float32)
        self.renderer = BevRenderer(self.terrain, self.resolution, self.config.n_agents)
        self._started = False

    def _make_action_space(self) -> gymnasium.Space:
        if self.config.action_type == "discrete":
            return gymnasium.spaces.Discrete(len(DISCRETE_ACTIONS))
        return gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)

    def command(self, action: Any) -> np.ndarray:
        """Normalised ``(v, w)`` of one agent's action (either action type)."""
        if self.config.action_type == "discrete":
            return DISCRETE_ACTIONS[int(action)]
        return np.asarray(action, float).reshape(2)

    def reset(self, seed: int | None = None, options: dict | None = None
              ) -> tuple[dict[str, np.ndarray], dict[str, dict]]:
        options = options or {}
        scripted = {key: None if options.get(key) is None else np.asarray(options[key], float)[None]
                    for key in ("starts", "goals", "headings")}
        obs = self.batch.reset(seed, **scripted)
        if seed is not None:
            for i, agent in enumerate(self.possible_agents):
                self.action_spaces[agent].seed(seed + i)
        self.agents = list(self.possible_agents)
        self.renderer.reset()
        self._started = True
        return ({agent: obs[0, i] for i, agent in enumerate(self.agents)},
                {agent: {} for agent in self.agents})

    def step(self, actions: dict[str, Any]) -> tuple[dict, dict, dict, dict, dict]:
        """One control period; agents missing from ``actions`` stand still."""
        commands = np.zeros((1, self.n_agents, 2))
        for i, agent in enumerate(self.possible_agents):
            if agent in actions:
                commands[0, i] = self.command(actions[agent])
        obs, rewards, terminated, truncated, components = self.batch.step(commands)
        team = float(rewards[0].mean())
        agents = self.possible_agents
        terms = self.batch.constraint_terms
        infos = {agent: {"reward_components": {name: float(components[name][0, i]) for name in COMPONENTS},
                         "constraint_terms": {name: float(terms[name][0, i]) for name in TERM_NAMES},
                         "team_reward": team,
                         "reached_goal": bool(self.batch.reached[0, i]),
                         "robot_collision": bool(self.batch.robot_hits[0, i]),
                         "terrain_collision": bool(self.batch.terrain_hits[0, i])}
                 for i, agent in enumerate(agents)}
        result = ({agent: obs[0, i] for i, agent in enumerate(agents)},
                  {agent: float(rewards[0, i]) for i, agent in enumerate(agents)},
                  {agent: bool(terminated[0]) for agent in agents},
                  {agent: bool(truncated[0]) for agent in agents},
                  infos)
        if terminated[0] or truncated[0]:
            self.agents = []
        return result

    def state(self) -> np.ndarray:
        return self.batch.state()[0]

    def adjacency(self) -> np.ndarray:
        return distance_adjacency(self.batch.pos[0], self.config.comm_radius)

    def render(self) -> np.ndarray:
        batch = self.batch
        self.renderer.draw_trails(batch.trails, batch.t)
        return self.renderer.frames(batch.pos, batch.heading, batch.goal, batch.reached)[0]

    def _goal_sentence(self) -> str:
        """Where each robot (by render colour) is headed, as compass regions of the map."""
        regions = np.clip((self.batch.goal[0] / self.config.extent * 3).astype(int), 0, 2)
        parts = [f"the {COLOUR_NAMES[i % len(COLOUR_NAMES)]} robot to the {_COMPASS[row][col]}"
                 for i, (col, row) in enumerate(regions)]
        return f" Goals: {', '.join(parts)}."

    @property
    def prompt(self) -> str:
        return self.prompt_with(self.config.constraint)

    def prompt_with(self, constraint: str) -> str:
        """The prompt this world would have under ``constraint`` (same team, same goals): the prompts of
        one world's constraint family differ only in the constraint clause."""
        n = self.n_agents
        if n == 1:
            text = "One Jackal robot must drive to its goal across offroad terrain"
        else:
            text = (f"{number_word(n, capital=True)} Jackal robots must each drive to their own goal across "
                    "offroad terrain while avoiding collisions with each other")
        joiner = " and" if n > 1 else " while"
        text += f"{joiner} {clause(constraint)}"
        return text + (self._goal_sentence() if self._started else "")
