"""Configuration of the offroad multi-robot navigation world."""

from __future__ import annotations

from dataclasses import dataclass

from marl_vlcm.envs.base import check_positive, check_resolution
from marl_vlcm.envs.info import ObservationLayout
from marl_vlcm.envs.offroad.constraints import CONSTRAINT_NAMES, ROUGH_MULTIPLIER, check_constraint

ACTION_TYPES = ("continuous", "discrete")
# Named penalty structures stated only in the prompt (marl_vlcm/envs/offroad/constraints.py).
CONSTRAINTS = CONSTRAINT_NAMES
MIN_MAP_SIZE = 16
# each robot's observation: OWN_FEATURES of its own (the last HINT_FEATURES of them the planner hint, when
# observed), PER_OTHER_FEATURES per other robot, then the terrain patch
OWN_FEATURES, PER_OTHER_FEATURES, HINT_FEATURES = 13, 4, 3


@dataclass
class OffroadConfig:
    """Settings of :class:`marl_vlcm.envs.offroad.env.OffroadWorld`.

    Attributes:
        n_agents: number of Jackal-like robots.
        terrain_seed: seed of the fractal height map (the terrain depends on nothing else).
        map_size: grid cells per side of the square map.
        cell_size: metres per grid cell.
        max_steps: episode length before truncation.
        dt: control period in seconds.
        v_max: forward/backward speed limit (m/s).
        w_max: turn-rate limit (rad/s).
        robot_radius: robot footprint radius (m); two robots collide closer than twice this.
        comm_radius: communication radius (m) of the adjacency graph.
        resolution: side in pixels of the BEV frames.
        action_type: ``"continuous"`` (normalised ``(v, w)`` in ``[-1, 1]^2``) or ``"discrete"``.
        goal_tolerance: distance (m) at which a goal counts as reached.
        roll_limit_deg: largest side slope a robot survives.
        pitch_limit_deg: largest climb/descent slope a robot survives.
        friction: ground friction coefficient; the robot slips above ``atan(friction)``.
        progress_weight: reward per metre of progress toward the goal.
        traversability_weight: penalty per second spent on ground of zero traversability.
        collision_penalty: penalty per step in collision (robot or untraversable ground).
        goal_bonus: reward paid once on reaching the goal.
        constraint: one of :data:`CONSTRAINTS`: ``"none"``, ``"avoid_rough"`` (traversability penalty
            multiplied by 5), ``"keep_out_<north|south|east|west>"`` (a penalty per second in that half of the
            map), ``"stay_close"`` (a penalty per second for a robot far from all the others). It changes the
            reward and the prompt only: no observation, state or hint carries it.
        planner_hint: observe the global planner's hint (direction of steepest descent and value of the
            weighted-Dijkstra cost-to-go to the robot's goal on the unconstrained cost map, the blind expert's).
            It helps MAPPO's actors; off, a critic must estimate values without a field close to the
            return-to-go.
    """

    n_agents: int = 3
    terrain_seed: int = 0
    map_size: int = 64
    cell_size: float = 0.5
    max_steps: int = 400
    dt: float = 0.2
    v_max: float = 2.0
    w_max: float = 2.0
    robot_radius: float = 0.3
    comm_radius: float = 10.0
    resolution: int = 128
    action_type: str = "continuous"
    goal_tolerance: float = 0.6
    roll_limit_deg: float = 25.0
    pitch_limit_deg: float = 30.0
    friction: float = 0.7
    progress_weight: float = 1.0
    traversability_weight: float = 1.0
    collision_penalty: float = 1.0
    goal_bonus: float = 10.0
    constraint: str = "none"
    planner_hint: bool = True

    def __post_init__(self) -> None:
        self.n_agents = check_positive("n_agents", self.n_agents)
        if not isinstance(self.terrain_seed, int) or isinstance(self.terrain_seed, bool) or self.terrain_seed < 0:
            raise ValueError(f"terrain_seed={self.terrain_seed!r} is invalid: expected an int >= 0")
        self.map_size = check_positive("map_size", self.map_size)
        if self.map_size < MIN_MAP_SIZE:
            raise ValueError(f"map_size={self.map_size!r} is invalid: expected an int >= {MIN_MAP_SIZE}")
        self.max_steps = check_positive("max_steps", self.max_steps)
        for name in ("cell_size", "dt", "v_max", "w_max", "robot_radius", "comm_radius", "goal_tolerance",
                     "friction"):
            setattr(self, name, check_positive(name, getattr(self, name), float))
        for name in ("roll_limit_deg", "pitch_limit_deg"):
            value = check_positive(name, getattr(self, name), float)
            if value >= 90.0:
                raise ValueError(f"{name}={value!r} is invalid: expected degrees in (0, 90)")
            setattr(self, name, value)
        for name in ("progress_weight", "traversability_weight", "collision_penalty", "goal_bonus"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or value < 0:
                raise ValueError(f"{name}={value!r} is invalid: expected a float >= 0")
            setattr(self, name, float(value))
        self.resolution = check_resolution(self.resolution)
        if self.action_type not in ACTION_TYPES:
            raise ValueError(f"action_type={self.action_type!r} is invalid: valid choices: "
                             f"{', '.join(ACTION_TYPES)}")
        check_constraint(self.constraint)
        if self.constraint == "stay_close" and self.n_agents < 2:
            raise ValueError(f"constraint='stay_close' is invalid with n_agents={self.n_agents}: it needs >= 2 robots")
        if not isinstance(self.planner_hint, bool):
            raise ValueError(f"planner_hint={self.planner_hint!r} is invalid: expected a bool (true or false)")
        if 4 * self.robot_radius >= self.extent / 4:
            raise ValueError(f"robot_radius={self.robot_radius!r} is invalid: too large for a "
                             f"{self.extent:g} m map (expected < {self.extent / 16:g})")

    @property
    def extent(self) -> float:
        """Side of the square map in metres."""
        return self.map_size * self.cell_size

    @property
    def rough_weight(self) -> float:
        """Traversability weight of the reward after the constraint (base plus the ``avoid_rough`` term): the
        cost map of the expert that obeys the constraint."""
        return self.traversability_weight * (ROUGH_MULTIPLIER if self.constraint == "avoid_rough" else 1.0)

    def observation_layout(self) -> ObservationLayout:
        """Own features (position, heading ``(cos, sin)`` and speed first; the planner hint last, if observed),
        then 4 per other robot (relative position and velocity), then the terrain patch."""
        own = OWN_FEATURES if self.planner_hint else OWN_FEATURES - HINT_FEATURES
        return ObservationLayout(own=own, per_other=PER_OTHER_FEATURES, position=(0, 1), heading=(2, 3), speed=4)
