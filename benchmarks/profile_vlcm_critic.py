"""Where ``VlcmCritic.estimate_values`` spends its time: one MAPPO batch of ``offroad-3ag`` valued by the
frozen tiny MA-VLCM, split into stages (wall time, median over repeats).

Stages: layout (episodes and windows), frame preprocessing, vision tower, projector, pooling, graph module
(GAT), the language model, the rest of the windows' assembly ("tile, other") and of the forwards ("values,
other"). The batch is a seeded random-action rollout of ``--envs`` envs x ``--steps`` steps (the bench's
MAPPO iteration: 16 x 200), the critic an untrained tiny model seeded 0, so two checkouts value the same
batch with the same weights.

``--before SRC`` profiles another checkout of the package too (``SRC`` holds its ``marl_vlcm``), in
subprocesses that alternate with this one's, and checks that both give the same values.

Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/profile_vlcm_critic.py [--before SRC]``
(writes ``benchmarks/results/vlcm_critic_profile.json``).
"""

from __future__ import annotations

import argparse
import collections
import functools
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def profile(envs: int, steps: int, repeats: int, values_out: str) -> dict:
    """Stage seconds of each repeat (in the package on ``sys.path``), and the values saved to ``values_out``."""
    import torch

    from marl_vlcm.critics import make_critic
    from marl_vlcm.critics.vlcm.config import VlcmCriticConfig
    from marl_vlcm.envs.torchrl_env import make_train_env, world_info

    torch.set_num_threads(1)
    env = make_train_env("offroad-3ag", envs, seed=0, bev_resolution=64)
    torch.manual_seed(0)
    critic = make_critic(VlcmCriticConfig(), world_info(env, "offroad-3ag"))
    torch.manual_seed(0)
    batch = env.rollout(steps, break_when_any_done=False)
    seconds: dict[str, float] = collections.defaultdict(float)

    def timed(obj, name: str, stage: str) -> None:
        inner = getattr(obj, name)

        @functools.wraps(inner)
        def wrapper(*args, **kwargs):
            start = time.perf_counter()
            out = inner(*args, **kwargs)
            seconds[stage] += time.perf_counter() - start
            return out

        setattr(obj, name, wrapper)

    backbone, model = critic.model.backbone, critic.model.backbone.model.model
    timed(critic, "_layout", "layout")
    timed(critic, "_tile", "tile")
    timed(critic, "_values", "values")
    timed(backbone, "preprocess", "vision: preprocessing")
    timed(model.vision_tower, "forward", "vision: tower")
    timed(model.multi_modal_projector, "forward", "vision: projector")
    timed(model, "apply_pooling", "vision: pooling")
    timed(critic.model.graph, "forward", "graph module (GAT)")
    timed(backbone, "hidden_states_at" if hasattr(backbone, "hidden_states_at") else "hidden_states", "language model")
    runs = []
    for _ in range(repeats):
        seconds.clear()
        valued = batch.clone()
        start = time.perf_counter()
        critic.estimate_values(valued)
        seconds["total"] = time.perf_counter() - start
        vision = sum(v for k, v in seconds.items() if k.startswith("vision"))
        stage = dict(seconds)
        stage["tile, other"] = stage.pop("tile") - vision
        stage["values, other"] = stage.pop("values") - stage["graph module (GAT)"] - stage["language model"]
        runs.append(stage)
    torch.save({"root": valued["agents", "state_value"], "next": valued["next", "agents", "state_value"]}, values_out)
    return {"states": envs * steps, "runs": runs}


def run_child(source: Path, args: argparse.Namespace, values_out: str) -> dict:
    command = [sys.executable, __file__, "--child", "--envs", str(args.envs), "--steps", str(args.steps),
               "--repeats", str(args.repeats), "--values-out", values_out]
    env = {**os.environ, "PYTHONPATH": str(source), "OMP_NUM_THREADS": "1"}
    out = subprocess.run(command, cwd=source, env=env, check=True, capture_output=True, text=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--envs", type=int, default=16)
    parser.add_argument("--steps", type=int, default=200)
    parser.add_argument("--repeats", type=int, default=3, help="estimate_values calls per process")
    parser.add_argument("--rounds", type=int, default=2, help="alternating processes per checkout")
    parser.add_argument("--before", default=None)
    parser.add_argument("--child", action="store_true")
    parser.add_argument("--values-out", default=None)
    args = parser.parse_args()
    if args.child:
        print(json.dumps(profile(args.envs, args.steps, args.repeats, args.values_out)))
        return
    sys.path.insert(0, str(Path(__file__).parent))
    import torch

    from common import write_results

    sources = {"after": ROOT} | ({"before": Path(args.before).resolve()} if args.before else {})
    runs: dict[str, list[dict]] = {name: [] for name in sources}
    loads = []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.rounds):
            for name, source in sources.items():
                loads.append([round(x, 2) for x in os.getloadavg()])
                runs[name] += run_child(source, args, f"{tmp}/{name}.pt")["runs"]
        values = {name: torch.load(f"{tmp}/{name}.pt") for name in sources}
    medians = {name: {k: statistics.median(r[k] for r in reps) for k in reps[0]} for name, reps in runs.items()}
    results = {"states": args.envs * args.steps, "envs": args.envs, "steps": args.steps, "threads": 1,
               "command": " ".join(sys.argv), "load_averages": loads, "median_s": medians, "runs": runs}
    if args.before:
        results["max_abs_value_difference"] = max(float((values["after"][k] - values["before"][k]).abs().max())
                                                  for k in ("root", "next"))
        results["speedup"] = medians["before"]["total"] / medians["after"]["total"]
    for name, stage in medians.items():
        print(name, ", ".join(f"{k} {v:.3f}" for k, v in sorted(stage.items(), key=lambda kv: -kv[1])))
    if args.before:
        print(f"speedup {results['speedup']:.2f}x, max |value difference| {results['max_abs_value_difference']:.1e}")
    print(f"wrote {write_results('vlcm_critic_profile', results)}")


if __name__ == "__main__":
    main()
