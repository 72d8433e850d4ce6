"""On-policy value quality: realised discounted returns of a batch, and the critic's EV / Spearman on them."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from marl_vlcm.algorithms.value_quality import realised_returns, value_quality
from marl_vlcm.metrics import explained_variance, spearman


def test_realised_returns_stop_at_episode_ends_and_exclude_the_unfinished_tail() -> None:
    rewards = torch.tensor([[1.0, 2.0, 3.0, 4.0, 5.0]])
    done = torch.tensor([[False, True, False, False, False]])
    returns, complete = realised_returns(rewards, done, gamma=0.5)
    assert returns[0, 0] == pytest.approx(1 + 0.5 * 2) and returns[0, 1] == pytest.approx(2)
    assert complete.tolist() == [[True, True, False, False, False]]  # steps 2-4: episode still running


def synthetic_batch(values: torch.Tensor, rewards: torch.Tensor, done: torch.Tensor, n_agents: int = 2) -> TensorDict:
    b, t = rewards.shape
    return TensorDict({
        ("agents", "state_value"): values[..., None, None].expand(b, t, n_agents, 1).clone(),
        ("next", "agents", "reward"): rewards[..., None, None].expand(b, t, n_agents, 1).clone(),
        ("next", "done"): done[..., None]}, batch_size=[b, t])


def test_value_quality_is_perfect_for_the_true_returns_and_blind_to_the_tail() -> None:
    gen = torch.Generator().manual_seed(0)
    rewards = torch.rand(3, 20, generator=gen)
    done = torch.zeros(3, 20, dtype=torch.bool)
    done[:, 9] = True  # one complete episode of 10 steps per env, then an unfinished one
    returns, _ = realised_returns(rewards, done, 0.9)
    values = torch.from_numpy(returns).float()
    values[:, 10:] = 1e6  # the unfinished tail is excluded: wrong values there must not matter
    metrics = value_quality(synthetic_batch(values, rewards, done), gamma=0.9)
    assert metrics["train/value_ev_mc"] == pytest.approx(1.0)
    assert metrics["train/value_spearman_mc"] == pytest.approx(1.0)
    assert metrics["train/value_mc_fraction"] == pytest.approx(0.5)
    # a constant critic explains nothing; a reversed one ranks backwards
    flat = value_quality(synthetic_batch(torch.zeros(3, 20), rewards, done), 0.9)
    assert flat["train/value_ev_mc"] <= 0.0 and math.isnan(flat["train/value_spearman_mc"])
    reverse = value_quality(synthetic_batch(-values, rewards, done), 0.9)
    assert reverse["train/value_spearman_mc"] == pytest.approx(-1.0)


def test_no_finished_episode_gives_nan_not_an_error() -> None:
    metrics = value_quality(synthetic_batch(torch.zeros(2, 5), torch.ones(2, 5), torch.zeros(2, 5, dtype=torch.bool)),
                            0.99)
    assert math.isnan(metrics["train/value_ev_mc"]) and metrics["train/value_mc_fraction"] == 0.0


def test_explained_variance_and_spearman_match_their_definitions() -> None:
    rng = np.random.default_rng(0)
    y = rng.normal(size=200)
    pred = y + rng.normal(scale=0.5, size=200)
    assert explained_variance(pred, y) == pytest.approx(1 - np.var(y - pred) / np.var(y))
    from scipy.stats import spearmanr

    assert spearman(pred, y) == pytest.approx(spearmanr(pred, y).statistic)
    tied = np.round(y)  # sparse rewards: many equal returns
    assert spearman(pred, tied) == pytest.approx(spearmanr(pred, tied).statistic)
