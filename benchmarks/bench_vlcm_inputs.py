"""How far a 5-robot world's graph inputs lie outside what a 3-robot training set showed.

Collects small Offroad datasets of 3 and 5 robots (every expert level, 40-step episodes on a 24-cell map),
computes the MA-VLCM's graph inputs on clips of both, standardises the 5-robot ones with the 3-robot
statistics as ``set_input_statistics`` does (std floored at 0.1), and counts the input columns that were
constant in the 3-robot data but vary for 5 robots, the largest |z| and the share of entries beyond the +-5
clip. Two input sets: the graph's (own node features, per-edge relative features) and, for comparison, the
fixed-slot node features the graph read before (the observation with the other robots' slots moved last).

Run: ``.venv/bin/python benchmarks/bench_vlcm_inputs.py [--episodes 10]`` (writes
``benchmarks/results/vlcm_inputs_shift.json``).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import torch
import torch.nn.functional as F

from marl_vlcm import cli
from marl_vlcm.critics.vlcm.model import TIME_LEFT_SCALE, VisionLanguageCritic, VlcmModelConfig, world_layout
from marl_vlcm.data import ClipConfig, ClipDataset, collate_clips

from common import write_results


def collect(out: Path, n: int, episodes: int) -> Path:
    cli.main(["collect", f"env=offroad-{n}ag", f"out_dir={out}", f"episodes={episodes}", "+overrides.max_steps=40",
              "+overrides.map_size=24", "pilot_episodes=0", f"seed={n}"])
    return out


def slot_nodes(batch, cfg: VlcmModelConfig) -> torch.Tensor:
    """The node features with the other robots in fixed slots: ``[own, patch, slots]``, action, time left."""
    layout = world_layout("offroad-3ag")
    n = batch["obs"].shape[2]
    obs, slots = batch["obs"], layout.others(n)
    moved = torch.cat([obs[..., :layout.own], obs[..., layout.own + slots:],
                       obs[..., layout.own:layout.own + slots]], -1)
    left = (batch["time_left"] / TIME_LEFT_SCALE).clamp(max=1.0)[..., None, None].expand(*obs.shape[:3], 1)
    x = torch.cat([F.pad(moved, (0, cfg.obs_width - moved.shape[-1])),
                   F.pad(batch["actions"], (0, cfg.action_width - batch["actions"].shape[-1])), left], -1)
    return x[batch["valid"][..., None].expand(*obs.shape[:3])]


def shift(train: torch.Tensor, test: torch.Tensor) -> dict:
    constant = (train == train[:1]).all(0)
    varies = ~(test == train[:1]).all(0)
    z = (test - train.mean(0)) / train.std(0).clamp(min=0.1)
    return {"columns": train.shape[-1], "constant_in_training_varying_at_test": int((constant & varies).sum()),
            "max_abs_z": round(float(z.abs().max()), 2),
            "share_beyond_5": round(float((z.abs() > 5).float().mean()), 5)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--episodes", type=int, default=10)
    args = parser.parse_args()
    clip = ClipConfig(horizon=8, clips_per_episode=8, shuffle_buffer=0, frames=False, bootstrap=False)
    torch.manual_seed(0)
    cfg = VlcmModelConfig(gat_hidden=32, gat_heads=2)
    model = VisionLanguageCritic(cfg)
    rows = {}
    with tempfile.TemporaryDirectory() as tmp:
        for n in (3, 5):
            batch = collate_clips(list(ClipDataset(str(collect(Path(tmp) / f"o{n}", n, args.episodes)), clip)))
            inputs = model.graph_inputs(batch)
            rows[n] = {"graph nodes": inputs.nodes[inputs.agent_mask], "graph edges": inputs.edges[inputs.edge_mask],
                       "slot nodes": slot_nodes(batch, cfg)}
    results = {name: shift(rows[3][name], rows[5][name]) for name in rows[3]}
    results["data"] = {"episodes_per_world": args.episodes, "steps": 40, "map_size": 24, "train": "offroad-3ag",
                       "test": "offroad-5ag", "node_rows": {n: int(rows[n]["graph nodes"].shape[0]) for n in rows}}
    print(results)
    print(write_results("vlcm_inputs_shift", results))


if __name__ == "__main__":
    main()
