"""Batched TorchRL env over one :class:`RwareBatch`: all warehouses step in one numpy call.

It carries the keys and specs of the reference-backed path (``PettingZooWrapper`` over ``RwareWorld`` in a
``SerialEnv``), so MAPPO and the critics see no difference but speed.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from marl_vlcm.envs.rware.batch import N_ACTIONS, RwareBatch
from marl_vlcm.envs.rware.config import RwareConfig
from marl_vlcm.envs.seeding import EpisodeSeeds, Seed
from marl_vlcm.keys import AGENTS

_DONE_KEYS = ("done", "terminated", "truncated")


class RwareTorchEnv(EnvBase):
    """``num_envs`` RWARE warehouses as one TorchRL env of batch size ``[num_envs]``.

    Keys: ``("agents", "observation")`` ``[B, n, obs_dim]`` (rware's flattened observation), ``"state"``
    ``[B, state_dim]``, ``("agents", "action")`` ``[B, n]`` (``Discrete(5)`` indices), ``("agents", "reward")``
    ``[B, n, 1]``, and ``"done"`` / ``"terminated"`` / ``"truncated"`` at the root ``[B, 1]`` and per agent
    ``[B, n, 1]``: an episode only ends by truncation at ``max_steps``. A ``"_reset"`` mask resets the
    selected worlds, each with a fresh seed drawn from the env's generator; ``world_seeds`` holds the seed
    of every world's current episode.

    Args:
        config: the task (its ``resolution`` sizes the frames).
        num_envs: number of warehouses.
        device: device of the tensors.
        seed: seed of the per-world seed generator (``None``: fresh entropy), or a list: one generator per
            block of worlds (:mod:`marl_vlcm.envs.seeding`: the envs of several runs in one).
        team_reward: give every agent the mean reward of its world (the paper's team reward) instead of
            its own.
        frames: also emit each world's BEV ``"frame"`` ``[B, r, r, 3]`` uint8, its ``"adjacency"``
            ``[B, n, n]`` and ``"world_seed"`` ``[B, 1]`` (for critics that read them; drawing costs).
    """

    def __init__(self, config: RwareConfig, num_envs: int, device: str | torch.device = "cpu",
                 seed: Seed = None, team_reward: bool = True, frames: bool = False) -> None:
        super().__init__(device=device, batch_size=torch.Size([num_envs]))
        self.config, self.team_reward, self.frames = config, team_reward, frames
        self.batch = RwareBatch(config, num_envs)
        self.n_agents = n = config.n_agents
        self.world_seeds = np.zeros(num_envs, np.int64)
        self.episode_seeds = EpisodeSeeds(num_envs, seed)
        agents_shape = (num_envs, n)
        device = self.device
        self.observation_spec = Composite(
            {AGENTS: Composite(observation=Unbounded(agents_shape + (self.batch.obs_dim,), dtype=torch.float32,
                                                     device=device), shape=agents_shape, device=device),
             "state": Bounded(0.0, 1.0, (num_envs, self.batch.state_dim), dtype=torch.float32, device=device)},
            shape=self.batch_size, device=device)
        if frames:
            from marl_vlcm.envs.offroad.torchrl_env import visual_specs

            self.observation_spec.update(visual_specs(num_envs, n, config.resolution, device))
        self.action_spec = Composite(
            {AGENTS: Composite(action=Categorical(N_ACTIONS, agents_shape, dtype=torch.int64, device=device),
                               shape=agents_shape, device=device)},
            shape=self.batch_size, device=device)
        self.reward_spec = Composite(
            {AGENTS: Composite(reward=Unbounded(agents_shape + (1,), dtype=torch.float32, device=device),
                               shape=agents_shape, device=device)},
            shape=self.batch_size, device=device)
        flag = Categorical(2, (num_envs, 1), dtype=torch.bool, device=device)
        agent_flag = Categorical(2, agents_shape + (1,), dtype=torch.bool, device=device)
        self.done_spec = Composite(
            {**{key: flag.clone() for key in _DONE_KEYS},
             AGENTS: Composite({key: agent_flag.clone() for key in _DONE_KEYS}, shape=agents_shape,
                               device=device)},
            shape=self.batch_size, device=device)

    def _set_seed(self, seed: Seed) -> None:
        """Re-seed the generator(s) of the per-world episode seeds (:class:`EpisodeSeeds`)."""
        self.episode_seeds.reseed(seed)

    def _tensor(self, array: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(array).to(self.device)

    def _observe(self, obs: np.ndarray, truncated: np.ndarray) -> TensorDict:
        """Observation, state and done entries of all worlds (and the visual ones)."""
        b, n = obs.shape[:2]
        done = self._tensor(truncated[:, None].copy())
        not_done = torch.zeros_like(done)
        agent_done = done[:, None].expand(b, n, 1).clone()
        out = TensorDict(
            {AGENTS: TensorDict({"observation": self._tensor(obs), "done": agent_done,
                                 "terminated": torch.zeros_like(agent_done), "truncated": agent_done.clone()},
                                batch_size=(b, n)),
             "state": self._tensor(self.batch.state()), "done": done, "terminated": not_done,
             "truncated": done.clone()},
            batch_size=self.batch_size, device=self.device)
        if self.frames:
            out["frame"] = self._tensor(self.batch.frames())
            out["adjacency"] = self._tensor(self.batch.adjacency())
            out["world_seed"] = self._tensor(self.world_seeds[:, None].copy())
        return out

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        """Reset the worlds selected by ``"_reset"`` (root or per agent; all of them without one)."""
        mask = np.ones(self.batch.num_worlds, bool)
        if tensordict is not None:
            keys = tensordict.keys(True)
            if "_reset" in keys:
                mask = tensordict.get("_reset").reshape(self.batch.num_worlds, -1).any(-1).cpu().numpy()
            elif (AGENTS, "_reset") in keys:
                mask = tensordict.get((AGENTS, "_reset")).reshape(self.batch.num_worlds, -1).any(-1).cpu().numpy()
        self.world_seeds[mask] = self.episode_seeds.draw(mask)
        obs = self.batch.reset(self.world_seeds.tolist(), mask=mask)
        return self._observe(obs, np.zeros(self.batch.num_worlds, bool))

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Advance every world by one step."""
        actions = tensordict.get((AGENTS, "action")).detach().cpu().numpy()
        obs, rewards, truncated = self.batch.step(actions)
        if self.team_reward:
            rewards = np.broadcast_to(rewards.mean(-1, keepdims=True), rewards.shape)
        out = self._observe(obs, truncated)
        out.set((AGENTS, "reward"), self._tensor(np.ascontiguousarray(rewards[..., None], np.float32)))
        return out
