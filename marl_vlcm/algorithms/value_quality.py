"""On-policy value quality: how well the critic's values predict the returns MAPPO's own policy realises.

Per collected ``[B, T]`` batch (after GAE, so ``("agents", "state_value")`` holds the critic's values):
the discounted team return of each step is computed backwards from the batch's rewards and ``done``
flags, ``G_t = r_t + gamma (1 - done_t) G_{t+1}``. Only steps whose episode ends inside the batch
(terminated or truncated at the time limit) have a realised return; the steps of an episode still running
at the batch's end (its tail, which GAE bootstraps with the critic) are excluded, so that the target owes
nothing to the critic it judges. Logged: explained variance and Spearman rank correlation of the values
against those returns, and the fraction of the batch's steps they cover.
"""

from __future__ import annotations

import numpy as np
import torch
from tensordict import TensorDictBase

from marl_vlcm.keys import DONE, REWARD, STATE_VALUE
from marl_vlcm.metrics import explained_variance, spearman


def realised_returns(rewards: torch.Tensor | np.ndarray, done: torch.Tensor | np.ndarray,
                     gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """``(returns, complete)``, both ``[B, T]`` numpy arrays: the discounted return of each step to the end
    of its episode, and whether that end lies inside the batch (``False`` on the unfinished tail of each
    row). One backward pass over ``T`` in numpy (a torch op per step costs several times more)."""
    rewards, done = np.asarray(rewards, np.float64), np.asarray(done, bool)
    returns, complete = np.empty_like(rewards), np.empty_like(done)
    running, ended = np.zeros(rewards.shape[0]), np.zeros(rewards.shape[0], bool)
    keep = 1.0 - done  # 0 where an episode ends: the return restarts there
    for t in range(rewards.shape[1] - 1, -1, -1):
        running = rewards[:, t] + gamma * keep[:, t] * running
        ended |= done[:, t]
        returns[:, t], complete[:, t] = running, ended
    return returns, complete


def value_quality(batch: TensorDictBase, gamma: float) -> dict[str, float]:
    """``train/value_ev_mc``, ``train/value_spearman_mc`` and ``train/value_mc_fraction`` of a valued
    ``[B, T]`` batch (team reward and value: the mean over agents)."""
    rewards = batch["next", *REWARD].mean(-2).squeeze(-1)  # [B, T]
    done = batch["next", DONE].squeeze(-1)
    values = batch[STATE_VALUE].mean(-2).squeeze(-1)
    if rewards.ndim != 2:
        raise ValueError(f"value_quality expects a [B, T] batch; got batch size {list(batch.batch_size)}")
    returns, complete = realised_returns(rewards.cpu().numpy(), done.cpu().numpy(), gamma)
    pred, truth = values.detach().cpu().double().numpy()[complete], returns[complete]
    return {"train/value_ev_mc": explained_variance(pred, truth), "train/value_spearman_mc": spearman(pred, truth),
            "train/value_mc_fraction": float(complete.mean())}
