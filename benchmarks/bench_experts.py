"""Scripted experts: team-return spread across suboptimality knobs, and the offroad expert's success rate.

Team return = sum over steps of the mean per-agent reward (the paper's team reward), per episode.
Offroad success = every robot reached its goal; a collision is any step with a non-zero collision term.

Run: ``.venv/bin/python benchmarks/bench_experts.py [--episodes 5] [--success-episodes 100]``
(writes ``benchmarks/results/experts.json`` and prints a markdown table).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from marl_vlcm.envs import ExpertKnobs, make, make_expert

from common import write_results

KNOBS = {
    "expert": ExpertKnobs(),
    "noise 0.3": ExpertKnobs(action_noise=0.3),
    "miss goal 0.5": ExpertKnobs(miss_goal_prob=0.5),
    "collide 0.2": ExpertKnobs(collision_prob=0.2),
    "epsilon 0.3": ExpertKnobs(epsilon=0.3),
    "epsilon 0.7": ExpertKnobs(epsilon=0.7),
    "random": ExpertKnobs(epsilon=1.0),
}
WORLDS = ("rware-tiny-2ag", "rware-tiny-4ag", "rware-small-4ag", "offroad-3ag")


def episode(world: str, knobs: ExpertKnobs, seed: int, **overrides) -> dict:
    """One seeded episode: team return, whether all goals were reached, whether anything collided."""
    env = make(world, **overrides)
    expert = make_expert(env, knobs, seed)
    env.reset(seed=seed)
    expert.reset(seed)
    team_return, collided, steps = 0.0, False, 0
    infos: dict = {}
    while env.agents:
        _, rewards, _, _, infos = env.step(expert.act())
        team_return += float(np.mean(list(rewards.values())))
        collided |= any(i["reward_components"].get("collision", 0.0) != 0.0 for i in infos.values())
        steps += 1
    success = all(i.get("reached_goal", False) for i in infos.values()) if infos else False
    return {"return": team_return, "success": success, "collided": collided, "steps": steps}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--episodes", type=int, default=5, help="episodes per world and knob setting")
    parser.add_argument("--success-episodes", type=int, default=100, help="offroad success-rate episodes")
    args = parser.parse_args()

    spread: dict = {}
    for world in WORLDS:
        spread[world] = {}
        for label, knobs in KNOBS.items():
            start = time.perf_counter()
            returns = [episode(world, knobs, seed)["return"] for seed in range(args.episodes)]
            spread[world][label] = {"mean": float(np.mean(returns)), "std": float(np.std(returns)),
                                    "episodes_per_s": args.episodes / (time.perf_counter() - start)}
    print("| knobs | " + " | ".join(WORLDS) + " |\n|---|" + "---|" * len(WORLDS))
    for label in KNOBS:
        cells = [f"{spread[w][label]['mean']:.2f} ± {spread[w][label]['std']:.2f}" for w in WORLDS]
        print(f"| {label} | " + " | ".join(cells) + " |")

    success = {}
    for world in ("offroad-3ag", "offroad-5ag"):
        runs = [episode(world, ExpertKnobs(), 1000 + seed) for seed in range(args.success_episodes)]
        success[world] = {
            "episodes": len(runs),
            "all_goals_rate": float(np.mean([r["success"] for r in runs])),
            "collision_free_rate": float(np.mean([not r["collided"] for r in runs])),
            "success_without_collision_rate": float(np.mean([r["success"] and not r["collided"] for r in runs])),
            "mean_steps": float(np.mean([r["steps"] for r in runs])),
        }
        s = success[world]
        print(f"{world} expert, {s['episodes']} seeded episodes: all goals {100 * s['all_goals_rate']:.0f}%, "
              f"collision-free {100 * s['collision_free_rate']:.0f}%, both "
              f"{100 * s['success_without_collision_rate']:.0f}%")
    print("wrote", write_results("experts", {"episodes": args.episodes, "spread": spread, "offroad_success": success}))


if __name__ == "__main__":
    main()
