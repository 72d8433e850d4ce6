"""The PPO update of K stacked seeds against one seed's, on one batch: seconds per seed, GFLOP/s and where it goes.

One batch is collected with the given config (default ``env=offroad-3ag preset=offroad``) and its advantages
computed; then one seed's ``Mappo.update`` and ``StackedMappo.update`` of K learners on K copies of it are
each timed ``--repeats`` times (best kept), with the update's FLOPs from ``torch.profiler`` (``with_flops``)
and the shares of the stacked update's top operators. The matmul peak is one of the actor's hidden-layer
shapes, ``[rows, 128] @ [128, 128]`` and its K-batched form, timed back to back.

``OMP_NUM_THREADS=1 python benchmarks/profile_seeds.py --k 8`` (quiet machine). Writes
``benchmarks/results/seeds_update_profile.json``.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import torch
from torch.profiler import profile

from common import write_results


def best(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        times.append(time.perf_counter() - start)
    return min(times)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=8)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("overrides", nargs="*", default=["env=offroad-3ag", "preset=offroad"])
    args = parser.parse_args()
    torch.set_num_threads(1)
    from marl_vlcm import configs
    from marl_vlcm.algorithms.seeds import StackedMappo
    from marl_vlcm.jobs.train import Trainer

    root = tempfile.mkdtemp(prefix="profile-seeds-")

    def trainer(seed: int) -> Trainer:
        node, _ = configs.compose("train", [*args.overrides, f"seed={seed}", f"run_dir={root}/{seed}",
                                            "logger.wandb=false", "eval.episodes=0"])
        return Trainer(configs.merged(node, {}))

    trainers = [trainer(seed) for seed in range(args.k)]
    batch = trainers[0]._collect()
    trainers[0].learner.advantages(batch)
    alone = lambda: trainers[0].learner.update(batch.clone(), torch.Generator().manual_seed(0))  # noqa: E731
    stacked = StackedMappo([t.learner for t in trainers])
    together = lambda: stacked.update([batch.clone() for _ in trainers],  # noqa: E731
                                      [torch.Generator().manual_seed(s) for s in range(args.k)])
    with profile(with_flops=True) as prof:
        alone()
    flops = sum(event.flops for event in prof.key_averages())
    alone_s, together_s = best(alone, args.repeats), best(together, args.repeats)
    with profile() as prof:
        together()
    events = prof.key_averages()
    total = sum(e.self_cpu_time_total for e in events)
    shares = {e.key: e.self_cpu_time_total / total for e in sorted(events, key=lambda e: -e.self_cpu_time_total)[:6]}
    # the actor's rows per minibatch (frames x agents)
    rows = batch["agents", "observation"].shape[:-1].numel() // trainers[0].cfg.algorithm.minibatches
    a, w = torch.randn(rows, 128), torch.randn(128, 128)
    mm = best(lambda: [a @ w for _ in range(50)], 3) / 50
    ab, wb = torch.randn(args.k, rows, 128), torch.randn(args.k, 128, 128)
    bmm = best(lambda: [torch.bmm(ab, wb) for _ in range(10)], 3) / 10
    out = {"command": " ".join(sys.argv), "overrides": args.overrides, "k": args.k, "threads": 1,
           "load": os.getloadavg(), "update_gflop_per_seed": flops / 1e9,
           "alone_update_s": alone_s, "together_update_s_per_seed": together_s / args.k,
           "alone_gflops": flops / 1e9 / alone_s, "together_gflops": args.k * flops / 1e9 / together_s,
           "matmul_rows": rows, "mm_peak_gflops": 2 * rows * 128 * 128 / mm / 1e9,
           "bmm_peak_gflops": args.k * 2 * rows * 128 * 128 / bmm / 1e9, "together_op_shares": shares}
    print(f"update per seed: alone {alone_s:.2f} s ({out['alone_gflops']:.1f} GFLOP/s), K={args.k} together "
          f"{together_s / args.k:.2f} s ({out['together_gflops']:.1f} GFLOP/s); matmul peak "
          f"{out['mm_peak_gflops']:.1f} (batched {out['bmm_peak_gflops']:.1f}) GFLOP/s; stacked ops: "
          + ", ".join(f"{k} {v:.0%}" for k, v in shares.items()))
    print(f"wrote {write_results('seeds_update_profile', out)}")


if __name__ == "__main__":
    main()
