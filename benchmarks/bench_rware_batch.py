"""RWARE throughput on one core: the reference ``rware`` warehouse against ``RwareBatch``, side by side.

- env steps/s (one step of every agent of one world) on uniform random actions for ``rware-tiny-2ag``,
  ``rware-tiny-4ag`` and ``rware-small-4ag``: the reference (one ``Warehouse``) and the batched world at
  B = 1, 64, 256, 1024 worlds, measured one after the other in the same process;
- one MAPPO iteration of ``train env=rware-tiny-4ag preset=rware`` (``critic=mlp``; ``--actor mlp``: with
  ``actor.rnn=false``) with each backend: frames/s and the share of the iteration's wall-clock spent inside
  the env (its ``_step``/``_reset``).

The CPU is shared, so the load average is recorded beside the figures and the ratios are the robust part.
Run: ``OMP_NUM_THREADS=1 .venv/bin/python benchmarks/bench_rware_batch.py`` (writes
``benchmarks/results/rware_batch.json``).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import torch  # noqa: E402
from omegaconf import OmegaConf  # noqa: E402

from marl_vlcm.envs import make_config  # noqa: E402
from marl_vlcm.envs.rware import RwareBatch  # noqa: E402
from marl_vlcm.envs.rware.env import make_warehouse  # noqa: E402

from common import best_rate, write_results  # noqa: E402

WORLDS = ("rware-tiny-2ag", "rware-tiny-4ag", "rware-small-4ag")
BATCHES = (1, 64, 256, 1024)
PRESET = Path(__file__).resolve().parents[1] / "marl_vlcm" / "conf" / "preset" / "rware.yaml"


def reference_rate(name: str, steps: int, repeats: int) -> float:
    """Env steps/s of one reference warehouse, episodes restarted at ``max_steps``."""
    config = make_config(name)
    warehouse = make_warehouse(config)
    actions = np.random.default_rng(0).integers(0, 5, size=(steps, config.n_agents)).tolist()

    def run() -> int:
        warehouse.reset(seed=0)
        for a in actions:
            if warehouse.step(a)[2]:
                warehouse.reset()
        return steps
    return best_rate(run, repeats)


def batched_rate(name: str, num_worlds: int, env_steps: int, repeats: int) -> tuple[float, float]:
    """Env steps/s of ``RwareBatch`` with ``num_worlds`` worlds, truncated worlds reset, and the world-steps
    per 10,000 whose movement tie went through networkx."""
    config = make_config(name)
    batch = RwareBatch(config, num_worlds)
    steps = max(20, env_steps // num_worlds)
    actions = np.random.default_rng(0).integers(0, 5, size=(steps, num_worlds, config.n_agents))
    none = [None] * num_worlds

    def run() -> int:
        batch.reset(list(range(num_worlds)))
        for a in actions:
            truncated = batch.step(a)[2]
            if truncated.any():
                batch.reset(none, mask=truncated)
        return steps * num_worlds
    rate = best_rate(run, repeats)
    return rate, 1e4 * batch.tie_worlds / (repeats * steps * num_worlds)


def mappo_iteration(backend: str, frames_per_batch: int, iterations: int, rnn: bool) -> dict:
    """Frames/s of ``train env=rware-tiny-4ag preset=rware actor.rnn=<rnn>`` iterations and the env's share
    of them."""
    from marl_vlcm.critics.mlp.config import MlpCriticConfig
    from marl_vlcm.jobs.train import Trainer
    from marl_vlcm.jobs.train_config import EnvConfig, TrainConfig

    with tempfile.TemporaryDirectory() as run_dir:
        cfg = OmegaConf.merge(OmegaConf.structured(TrainConfig(env=EnvConfig(name="rware-tiny-4ag"),
                                                               critic=MlpCriticConfig())),
                              OmegaConf.load(PRESET),
                              {"env": {"backend": backend}, "actor": {"rnn": rnn}, "frames_per_batch": frames_per_batch,
                               "total_frames": frames_per_batch * iterations, "run_dir": run_dir, "threads": 1,
                               "eval": {"episodes": 0}, "checkpoint_every": 10 ** 6})
        trainer = Trainer(OmegaConf.to_object(cfg))
        clock = _time_env(trainer.collector.env.base_env)
        rows = []
        for _ in range(iterations):
            clock["s"] = 0.0
            start = time.perf_counter()
            metrics = trainer._iteration()
            wall = time.perf_counter() - start
            rows.append({"frames_per_s": round(frames_per_batch / wall, 1), "wall_s": round(wall, 2),
                         "env_s": round(clock["s"], 2), "env_share": round(clock["s"] / wall, 3),
                         "collection_s": round(metrics["time/collection_s"], 2),
                         "training_s": round(metrics["time/critic_s"] + metrics["time/training_s"], 2)})
        trainer.collector.shutdown()
    best = max(rows[1:] or rows, key=lambda r: r["frames_per_s"])  # the first iteration warms up
    return {"backend": backend, "frames_per_batch": frames_per_batch, "num_envs": cfg.env.num_envs,
            "best": best, "iterations": rows}


def _time_env(env) -> dict:
    """Accumulate the seconds spent in ``env._step``/``env._reset`` into the returned dict's ``"s"``."""
    clock = {"s": 0.0}
    for name in ("_step", "_reset"):
        inner = getattr(env, name)

        def timed(*args, _inner=inner, **kwargs):
            start = time.perf_counter()
            out = _inner(*args, **kwargs)
            clock["s"] += time.perf_counter() - start
            return out
        setattr(env, name, timed)
    return clock


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--reference-steps", type=int, default=2000)
    parser.add_argument("--env-steps", type=int, default=100_000, help="batched env steps per measurement")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--frames-per-batch", type=int, default=16_000)
    parser.add_argument("--iterations", type=int, default=2)
    parser.add_argument("--actor", choices=["gru", "mlp"], default="gru",
                        help="the MAPPO iteration's actor: the preset's GRU or the feed-forward one")
    args = parser.parse_args()
    torch.set_num_threads(1)
    results = {"command": "OMP_NUM_THREADS=1 python benchmarks/bench_rware_batch.py "
                          f"--reference-steps {args.reference_steps} --env-steps {args.env_steps} "
                          f"--repeats {args.repeats} --frames-per-batch {args.frames_per_batch} "
                          f"--iterations {args.iterations} --actor {args.actor}",
               "threads": 1, "load_average_before": os.getloadavg(), "env_steps_per_s": {}}
    for name in WORLDS:
        row = {"reference": round(reference_rate(name, args.reference_steps, args.repeats))}
        for b in BATCHES:
            rate, ties = batched_rate(name, b, args.env_steps, args.repeats)
            row[f"batched_B{b}"] = round(rate)
        row["tie_worlds_per_10k_steps"] = round(ties, 1)
        row["speedup_B256"] = round(row["batched_B256"] / row["reference"], 1)
        results["env_steps_per_s"][name] = row
        print(name, row, flush=True)
    results["mappo_tiny_4ag"] = [mappo_iteration(backend, args.frames_per_batch, args.iterations, args.actor == "gru")
                                 for backend in ("batched", "reference")]
    for row in results["mappo_tiny_4ag"]:
        print(row["backend"], row["best"], flush=True)
    results["load_average_after"] = os.getloadavg()
    print(write_results("rware_batch", results))


if __name__ == "__main__":
    main()
