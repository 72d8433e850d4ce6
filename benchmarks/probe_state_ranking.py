"""How well can a state-only model rank RWARE returns? A ceiling probe for the MA-VLCM's Spearman.

A GRU over the last 32 steps of per-agent observations and previous actions (plus, with ``--time-left``,
the steps left before the time limit) regresses the discounted return-to-go (gamma 0.99) on the training
episodes of one world; Spearman is measured on all steps of the test episodes and on random subsets of 100
(as ``evaluate-critic`` samples). No frames, no graph, no language: it says whether the information is in
the states, not what the MA-VLCM reaches.

Run: ``.venv/bin/python benchmarks/probe_state_ranking.py rware-tiny-2ag [--train DIR] [--test DIR]``
(the ``bench_vlcm.py`` data by default; writes ``benchmarks/results/probe_state_ranking.json``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np
import torch
from scipy.stats import spearmanr

from marl_vlcm.data import decode_episode, discounted_returns, read_samples

from common import write_results

ROOT = Path(__file__).resolve().parents[1]
H = 32


def load(directory: Path) -> list:
    return [decode_episode(s, str(shard))
            for shard in sorted(directory.glob("*.tar")) for s in read_samples(str(shard))]


def sequences(episodes: list, time_left: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """``[N, H, features]`` causal windows ending at every step, and each step's return-to-go."""
    windows, targets = [], []
    for e in episodes:
        steps = e.steps
        obs = (e.obs * e.mask[None]).reshape(steps, -1)
        if e.meta["action"]["kind"] == "discrete":
            actions = np.eye(int(e.meta["action"]["dim"]))[e.actions].reshape(steps, -1)
        else:
            actions = e.actions.reshape(steps, -1)
        previous = np.concatenate([np.zeros_like(actions[:1]), actions[:-1]])
        left = (e.meta["world_config"]["max_steps"] - np.arange(steps))[:, None] / 500.0 * time_left
        features = np.concatenate([obs, previous, left], 1).astype(np.float32)
        features = np.concatenate([np.zeros((H - 1, features.shape[1]), np.float32), features])
        windows.append(np.stack([features[t:t + H] for t in range(steps)]))
        targets.append(discounted_returns(e.team_rewards(), 0.99)[:steps])
    return torch.tensor(np.concatenate(windows)), torch.tensor(np.concatenate(targets), dtype=torch.float32)


def probe(train: list, test: list, time_left: bool, iterations: int, seed: int) -> dict:
    torch.manual_seed(seed)
    x_train, y_train = sequences(train, time_left)
    x_test, y_test = sequences(test, time_left)
    mean, std = x_train.mean((0, 1)), x_train.std((0, 1)) + 1e-6
    scale = y_train.std()
    encoder = torch.nn.Sequential(torch.nn.Linear(x_train.shape[-1], 128), torch.nn.GELU())
    gru, head = torch.nn.GRU(128, 128, batch_first=True), torch.nn.Linear(256, 1)
    optimizer = torch.optim.AdamW([*encoder.parameters(), *gru.parameters(), *head.parameters()], 1e-3,
                                  weight_decay=0.01)

    def predict(x: torch.Tensor) -> torch.Tensor:
        z = encoder((x - mean) / std)
        out, _ = gru(z)
        return head(torch.cat([out[:, -1], z[:, -1]], -1)).squeeze(-1)

    for _ in range(iterations):
        index = torch.randint(len(x_train), (128,))
        loss = ((predict(x_train[index]) - y_train[index] / scale) ** 2).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        pred = torch.cat([predict(x_test[i:i + 2048]) for i in range(0, len(x_test), 2048)]).numpy()
    truth = y_test.numpy()
    rng = np.random.default_rng(seed)
    subsets = [rng.choice(len(truth), 100, replace=False) for _ in range(50)]
    return {"spearman_all_steps": float(spearmanr(pred, truth).statistic),
            "spearman_100_clips_mean": float(np.mean([spearmanr(pred[s], truth[s]).statistic for s in subsets])),
            "train_episodes": len(train), "test_episodes": len(test)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("worlds", nargs="+")
    parser.add_argument("--train", type=Path, default=ROOT / "runs" / "vlcm" / "data" / "train")
    parser.add_argument("--test", type=Path, default=ROOT / "runs" / "vlcm" / "data" / "test")
    parser.add_argument("--iterations", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    results = {}
    for world in args.worlds:
        train, test = load(args.train / world), load(args.test / world)
        for time_left in (False, True):
            out = probe(train, test, time_left, args.iterations, args.seed)
            results[f"{world}/time_left={time_left}"] = out
            print(f"{world} time_left={time_left}: Spearman {out['spearman_all_steps']:.3f} on all test steps, "
                  f"{out['spearman_100_clips_mean']:.3f} on 100-clip subsets ({out['train_episodes']} train episodes)")
    print(f"wrote {write_results('probe_state_ranking', results)}")


if __name__ == "__main__":
    main()
