"""Batched TorchRL env over one :class:`OffroadBatch`: all worlds step in one numpy call."""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from marl_vlcm.envs.base import distance_adjacency
from marl_vlcm.envs.offroad.config import OffroadConfig
from marl_vlcm.envs.offroad.env import DISCRETE_ACTIONS
from marl_vlcm.envs.offroad.world import OBS_BOUND, OffroadBatch
from marl_vlcm.envs.seeding import EpisodeSeeds, Seed
from marl_vlcm.keys import AGENTS


def visual_specs(num_envs: int, n_agents: int, resolution: int, device) -> dict:
    """Specs of the visual keys a world emits for critics that read them (``bev_resolution``)."""
    lead = (num_envs,) if num_envs else ()
    return {"frame": Bounded(0, 255, lead + (resolution, resolution, 3), dtype=torch.uint8, device=device),
            "adjacency": Bounded(0, 1, lead + (n_agents, n_agents), dtype=torch.uint8, device=device),
            "world_seed": Unbounded(lead + (1,), dtype=torch.int64, device=device)}


class OffroadTorchEnv(EnvBase):
    """``num_envs`` offroad worlds as one TorchRL env of batch size ``[num_envs]``.

    Keys: ``("agents", "observation")`` ``[B, n, obs_dim]``, ``"state"`` ``[B, state_dim]``,
    ``"episode_success"`` ``[B, 1]`` (every robot of the world at its goal), ``("agents", "action")``
    (``[B, n, 2]`` in ``[-1, 1]`` or ``[B, n]`` indices of ``DISCRETE_ACTIONS``), ``("agents", "reward")``
    ``[B, n, 1]`` and world-level ``"done"`` / ``"terminated"`` / ``"truncated"`` ``[B, 1]``. A ``"_reset"``
    mask resets only the selected worlds, each with a fresh seed drawn from the env's generator;
    ``world_seeds`` holds the seed of every world's current episode.

    Args:
        config: the world settings.
        num_envs: number of worlds.
        device: device of the tensors.
        seed: seed of the per-world seed generator (``None``: fresh entropy), or a list: one generator per
            block of worlds (:mod:`marl_vlcm.envs.seeding`: the envs of several runs in one).
        team_reward: give every robot the mean reward of its world (the paper's team reward) instead
            of its own.
        bev_resolution: also emit each world's BEV ``"frame"`` ``[B, r, r, 3]`` uint8, its ``"adjacency"``
            ``[B, n, n]`` and ``"world_seed"`` ``[B, 1]`` (for critics that read them; rendering costs).
    """

    def __init__(self, config: OffroadConfig, num_envs: int, device: str | torch.device = "cpu",
                 seed: Seed = None, team_reward: bool = True, bev_resolution: int | None = None) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config = config
        self.bev_resolution = bev_resolution
        self.team_reward = team_reward
        self.batch = OffroadBatch(config, n_worlds=num_envs)
        self.n_agents = n = config.n_agents
        self.world_seeds = np.zeros(num_envs, np.int64)
        self.episode_seeds = EpisodeSeeds(num_envs, seed)
        self._discrete = config.action_type == "discrete"
        agents_shape = (num_envs, n)
        self.observation_spec = Composite(
            {AGENTS: Composite(
                observation=Bounded(-OBS_BOUND, OBS_BOUND, agents_shape + (self.batch.obs_dim,),
                                    dtype=torch.float32, device=self.device),
                shape=agents_shape, device=self.device),
             "state": Bounded(-OBS_BOUND, OBS_BOUND, (num_envs, self.batch.state_dim), dtype=torch.float32,
                              device=self.device),
             "episode_success": Categorical(2, (num_envs, 1), dtype=torch.bool, device=self.device)},
            shape=self.batch_size, device=self.device)
        if bev_resolution is not None:
            from marl_vlcm.envs.offroad.render import BevRenderer

            self.renderer = BevRenderer(self.batch.terrain, bev_resolution, n, n_worlds=num_envs)
            self.observation_spec.update(visual_specs(num_envs, n, bev_resolution, self.device))
        if self._discrete:
            action = Categorical(len(DISCRETE_ACTIONS), agents_shape, dtype=torch.int64, device=self.device)
        else:
            action = Bounded(-1.0, 1.0, agents_shape + (2,), dtype=torch.float32, device=self.device)
        self.action_spec = Composite(
            {AGENTS: Composite(action=action, shape=agents_shape, device=self.device)},
            shape=self.batch_size, device=self.device)
        self.reward_spec = Composite(
            {AGENTS: Composite(reward=Unbounded(agents_shape + (1,), dtype=torch.float32,
                                                      device=self.device),
                                     shape=agents_shape, device=self.device)},
            shape=self.batch_size, device=self.device)
        flag = Categorical(2, (num_envs, 1), dtype=torch.bool, device=self.device)
        self.done_spec = Composite(done=flag, terminated=flag.clone(), truncated=flag.clone(),
                                   shape=self.batch_size, device=self.device)

    def _set_seed(self, seed: Seed) -> None:
        """Re-seed the generator(s) of the per-world episode seeds (:class:`EpisodeSeeds`)."""
        self.episode_seeds.reseed(seed)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        """``array`` as a tensor on the env's device."""
        return torch.from_numpy(array).to(self.device)

    def _observe(self, obs: np.ndarray, terminated: np.ndarray, truncated: np.ndarray) -> TensorDict:
        """Observation, state, success and done entries of all worlds (and the visual ones)."""
        out = TensorDict(
            {AGENTS: TensorDict({"observation": self._tensor(obs)}, batch_size=obs.shape[:2]),
             "state": self._tensor(self.batch.state()),
             "episode_success": self._tensor(self.batch.reached.all(-1)[:, None]),
             "done": self._tensor((terminated | truncated)[:, None]),
             "terminated": self._tensor(terminated[:, None]),
             "truncated": self._tensor(truncated[:, None])},
            batch_size=self.batch_size, device=self.device)
        if self.bev_resolution is not None:
            batch = self.batch
            self.renderer.draw_trails(batch.trails, batch.t)
            out["frame"] = self._tensor(self.renderer.frames(batch.pos, batch.heading, batch.goal, batch.reached))
            out["adjacency"] = self._tensor(distance_adjacency(batch.pos, self.config.comm_radius))
            out["world_seed"] = self._tensor(self.world_seeds[:, None].copy())
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """Reset the worlds selected by ``tensordict["_reset"]`` (all of them without it)."""
        mask = np.ones(self.batch.n_worlds, bool)
        if tensordict is not None and "_reset" in tensordict.keys():
            mask = tensordict.get("_reset").reshape(-1).cpu().numpy()
        self.world_seeds[mask] = self.episode_seeds.draw(mask)
        obs = self.batch.reset(self.world_seeds, mask=mask)
        if self.bev_resolution is not None:
            self.renderer.reset(mask)
        not_done = np.zeros(self.batch.n_worlds, bool)
        return self._observe(obs, not_done, not_done)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Advance every world by one control period."""
        action = tensordict.get((AGENTS, "action")).detach().cpu().numpy()
        commands = DISCRETE_ACTIONS[action] if self._discrete else action
        obs, rewards, terminated, truncated, _ = self.batch.step(commands)
        if self.team_reward:
            rewards = np.broadcast_to(rewards.mean(-1, keepdims=True), rewards.shape)
        out = self._observe(obs, terminated, truncated)
        out.set((AGENTS, "reward"), self._tensor(rewards[..., None].astype(np.float32)))
        return out
