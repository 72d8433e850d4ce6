"""marl-vlcm worlds (and VMAS tasks) as TorchRL envs with agents grouped under ``"agents"``.

Every env built here carries the same keys, so MAPPO and the critics never ask which world it is:
``("agents", "observation")`` ``[*B, n, obs_dim]``, ``("agents", "action")``, ``("agents", "reward")``
``[*B, n, 1]``, the global ``"state"`` ``[*B, state_dim]``, root ``done``/``terminated``/``truncated``
``[*B, 1]`` and ``("agents", "episode_reward")`` (the running episode return, from ``RewardSum``).
"""

from __future__ import annotations

import importlib.util
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase, FlattenObservation, RewardSum, SerialEnv, StepCounter, Transform, TransformedEnv
from torchrl.envs.libs.pettingzoo import PettingZooWrapper

from marl_vlcm.envs.base import MultiAgentWorld
from marl_vlcm.envs.info import WorldInfo
from marl_vlcm.envs.registry import make, make_config, names, observation_layout
from marl_vlcm.envs.seeding import Seed
from marl_vlcm.keys import AGENTS, EPISODE_RETURN, OBSERVATION, REWARD, STATE

AGENTS_GROUP = AGENTS
# BenchMARL 1.5.2's task configs, so that runs compare with its published ones.
VMAS_TASKS = {
    "balance": {"n_agents": 4, "package_mass": 5, "random_package_pos_on_line": True},
    "navigation": {"n_agents": 3, "collisions": True, "agents_with_same_goal": 1, "observe_all_goals": False,
                   "shared_rew": False, "split_goals": False, "lidar_range": 0.35, "agent_radius": 0.1},
}
VMAS_PREFIX = "vmas/"
# How a marl-vlcm world is simulated for training: "batched" steps all copies in one numpy call (the
# offroad and rware-* worlds), "reference" wraps one PettingZoo world per copy in a SerialEnv.
BACKENDS = ("batched", "reference")
VMAS_MAX_STEPS = 100


def train_env_names() -> list[str]:
    """Every name ``make_train_env`` accepts: the marl-vlcm worlds and ``vmas/<task>``."""
    return names() + [VMAS_PREFIX + task for task in VMAS_TASKS]


class VisualPettingZooWrapper(PettingZooWrapper):
    """``PettingZooWrapper`` that also emits the world's BEV ``"frame"`` ``[r, r, 3]`` uint8, its
    ``"adjacency"`` ``[n, n]`` and ``"world_seed"`` ``[1]`` (the episode's prompt is a function of the
    world and this seed) at every reset and step, for critics that read them."""

    def _make_specs(self, env) -> None:
        super()._make_specs(env)
        from marl_vlcm.envs.offroad.torchrl_env import visual_specs

        self.observation_spec.update(visual_specs(0, len(env.possible_agents), env.resolution, self.device))

    def _visual(self, out: TensorDictBase) -> TensorDictBase:
        out.set("frame", torch.from_numpy(self._env.render()).to(self.device))
        out.set("adjacency", torch.from_numpy(self._env.adjacency()).to(self.device))
        out.set("world_seed", torch.tensor([self._episode_seed], device=self.device))
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        self._episode_seed = int(kwargs.get("seed") or 0)
        return self._visual(super()._reset(tensordict, **kwargs))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self._visual(super()._step(tensordict))


def to_torchrl(world: str | MultiAgentWorld, device: str = "cpu", seed: int | None = None,
               bev_resolution: int | None = None, **overrides: Any) -> EnvBase:
    """Wrap one world (a registered name or an instance) with TorchRL's ``PettingZooWrapper`` (with the
    visual keys of :class:`VisualPettingZooWrapper` when ``bev_resolution`` is set)."""
    if overrides and not isinstance(world, str):
        raise ValueError(f"overrides {sorted(overrides)} given with a built world; pass a name instead")
    if bev_resolution is not None:
        if not isinstance(world, str):
            raise ValueError("bev_resolution needs a world name (the resolution is a world override)")
        overrides = {**overrides, "resolution": bev_resolution}
    env = make(world, **overrides) if isinstance(world, str) else world
    wrapper = PettingZooWrapper if bev_resolution is None else VisualPettingZooWrapper
    return wrapper(env, return_state=True, group_map={AGENTS_GROUP: list(env.possible_agents)},
                   categorical_actions=True, use_mask=False, seed=seed, device=device)


class TeamReward(Transform):
    """Replace each agent's reward by the team reward, the mean over agents (the paper's)."""

    def __init__(self) -> None:
        super().__init__(in_keys=[REWARD], out_keys=[REWARD])

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        reward = next_tensordict.get(REWARD)
        next_tensordict.set(REWARD, reward.mean(-2, keepdim=True).expand_as(reward))
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return tensordict_reset


def make_train_env(name: str, num_envs: int, device: str = "cpu", seed: Seed = None,
                   team_reward: bool = True, bev_resolution: int | None = None, backend: str = "batched",
                   **overrides: Any) -> EnvBase:
    """A batched TorchRL env of ``num_envs`` copies of world ``name`` for MAPPO.

    Args:
        name: a registered world or ``vmas/<task>`` (``balance``, ``navigation``).
        num_envs: parallel copies (batch size of the env).
        device: torch device of the env's tensors.
        seed: seeds the env (``None``: fresh entropy); a list seeds equal blocks of the copies, each as an env
            of its own would be (:mod:`marl_vlcm.envs.seeding`; the batched marl-vlcm worlds only).
        team_reward: train on the mean reward over agents (the paper's team reward).
        bev_resolution: also emit ``"frame"``, ``"adjacency"`` and ``"world_seed"`` (BEV frames of this
            size) for critics that read them; marl-vlcm worlds only.
        backend: one of ``BACKENDS``; VMAS is always batched.
        **overrides: world overrides (``max_steps`` included); for VMAS, scenario kwargs.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend={backend!r} is invalid: expected one of {list(BACKENDS)}")
    if isinstance(seed, Sequence) and (name.startswith(VMAS_PREFIX) or backend != "batched"):
        raise ValueError(f"seed={list(seed)} (one per block of copies) needs a batched marl-vlcm world; "
                         f"env={name!r} with backend={backend!r} takes one seed")
    if bev_resolution is not None and name.startswith(VMAS_PREFIX):
        raise ValueError(f"env={name!r} renders no BEV frames; critics that read frames need a marl-vlcm world")
    if name.startswith(VMAS_PREFIX):
        env = _vmas_env(name, num_envs, device, seed, **overrides)
    elif name not in names():
        raise ValueError(f"unknown env {name!r}; valid envs: {', '.join(train_env_names())}")
    elif name.startswith("rware") and backend == "batched":
        from marl_vlcm.envs.rware.torchrl_env import RwareTorchEnv

        resolution = {} if bev_resolution is None else {"resolution": bev_resolution}
        env = RwareTorchEnv(make_config(name, **{**overrides, **resolution}), num_envs=num_envs, device=device,
                            seed=seed, team_reward=team_reward, frames=bev_resolution is not None)
        team_reward = False  # already the team reward
    elif name.startswith("offroad") and backend == "batched":
        from marl_vlcm.envs.offroad.torchrl_env import OffroadTorchEnv

        env = OffroadTorchEnv(make_config(name, **overrides), num_envs=num_envs, device=device, seed=seed,
                              team_reward=team_reward, bev_resolution=bev_resolution)
        team_reward = False  # already the team reward
    else:
        make_config(name, **overrides)  # fail here, not in a worker, on a bad override
        env = SerialEnv(num_envs, lambda: to_torchrl(name, device=device, bev_resolution=bev_resolution, **overrides),
                        device=device)
        if seed is not None:
            env.set_seed(seed)
    env = TransformedEnv(env)
    if team_reward:
        env.append_transform(TeamReward())
    if STATE not in env.observation_spec.keys(True):
        # VMAS has no global state: the MAPPO convention is all agents' observations, concatenated.
        env.append_transform(FlattenObservation(-2, -1, in_keys=[OBSERVATION], out_keys=[STATE],
                                                allow_positive_dim=False))
    env.append_transform(RewardSum(in_keys=[REWARD], out_keys=[EPISODE_RETURN]))
    env.append_transform(StepCounter())
    return env


def episode_limit(name: str, overrides: dict[str, Any]) -> int:
    """The step limit of one episode of ``name`` with ``overrides``."""
    if name.startswith(VMAS_PREFIX):
        return int(overrides.get("max_steps", VMAS_MAX_STEPS))
    return make_config(name, **overrides).max_steps


def _vmas_env(name: str, num_envs: int, device: str, seed: int | None, **overrides: Any) -> EnvBase:
    task = name[len(VMAS_PREFIX):]
    if task not in VMAS_TASKS:
        raise ValueError(f"unknown env {name!r}; valid VMAS tasks: "
                         f"{', '.join(VMAS_PREFIX + t for t in VMAS_TASKS)}")
    if importlib.util.find_spec("vmas") is None:
        raise ModuleNotFoundError(f"env={name!r} needs the VMAS simulator: pip install 'marl-vlcm[vmas]'")
    from torchrl.envs.libs.vmas import VmasEnv

    kwargs = {"max_steps": VMAS_MAX_STEPS, **VMAS_TASKS[task], **overrides}
    env = VmasEnv(scenario=task, num_envs=num_envs, continuous_actions=True, device=device,
                  seed=seed, categorical_actions=True, **kwargs)
    # VmasEnv reads these two constants of the VMAS env on every step through EnvBase.__getattr__, which
    # lists dir(env) each time (~5% of a VMAS balance step): keep them as plain attributes
    for constant in ("n_agents", "continuous_actions"):
        env.__dict__[constant] = getattr(env._env, constant)
    return env


class WorldPrompts:
    """The prompt of world ``name`` (with ``overrides``) for an episode's reset seed, built once per seed:
    the env layer answers it, so a critic reading prompts never builds a world itself."""

    def __init__(self, name: str, overrides: dict[str, Any]) -> None:
        self.name, self.overrides = name, dict(overrides)
        self._cache: dict[int, str] = {}

    def __call__(self, seed: int) -> str:
        if seed not in self._cache:
            world = make(self.name, **self.overrides)
            world.reset(seed=seed)
            self._cache[seed] = world.prompt
        return self._cache[seed]


def world_info(env: EnvBase, name: str, overrides: dict[str, Any] | None = None) -> WorldInfo:
    """What a critic needs of an env built by :func:`make_train_env`: sizes, family, time limit,
    observation layout, frame resolution and prompts (see :class:`marl_vlcm.envs.info.WorldInfo`)."""
    from torchrl.data import Categorical, OneHot

    from marl_vlcm.keys import ACTION

    overrides = dict(overrides or {})
    obs = env.observation_spec[OBSERVATION]
    action = env.full_action_spec[ACTION]
    discrete = isinstance(action, (Categorical, OneHot))
    frames = env.observation_spec.get("frame", None)
    marl_world = not name.startswith(VMAS_PREFIX)
    return WorldInfo(name=name, n_agents=obs.shape[-2], obs_dim=obs.shape[-1],
                     state_dim=env.observation_spec[STATE].shape[-1],
                     action_dim=int(action.space.n) if discrete else int(action.shape[-1]), discrete=discrete,
                     overrides=tuple(sorted(overrides.items())), time_limit=episode_limit(name, overrides),
                     layout=observation_layout(name, **overrides) if marl_world else None,
                     frame_resolution=int(frames.shape[-2]) if frames is not None else None,
                     prompt=WorldPrompts(name, overrides) if marl_world else None)
