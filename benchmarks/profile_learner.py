"""Where one ``marl-vlcm train`` iteration spends its time, and the PPO update's FLOP/s against this CPU's peak.

One iteration of the given config (default: VMAS balance with ``preset=benchmarl``, the side-by-side of
``bench_benchmarl.py``) after one warm-up iteration, split into:

- collection (``Trainer._collect``), valuation (``critic.estimate_values``) and GAE;
- the update, step by step as :meth:`Mappo.update` runs it: minibatch slicing, loss forward, backward,
  gradient clipping, optimizer step, metric bookkeeping (each phase timed with its own clock; their sum is
  checked against one untimed ``Mappo.update`` on the same batch);
- a second collection split into policy network, distribution and sampling, the base env's step (for VMAS:
  the simulator and TorchRL's wrapper around it), the env's transforms, reset / ``step_mdp`` and the
  collector's own work;
- the loss forward further split, on the same minibatches in isolation: actor network, action distribution
  (construction + log-probability), critic forward, and the rest of ``MAPPOLoss`` (ratio, clipping, losses).

FLOPs: the matmuls of one minibatch's loss forward + backward (recorded with a ``TorchDispatchMode``, 2 m k n
each; the elementwise ops are left out), times the number of minibatches. Peak: the same matmul shapes
(recorded from that minibatch) timed
back to back with ``torch.mm`` at the update's thread count, and a 1024^3 fp32 matmul, best of several runs.

Run: ``python benchmarks/profile_learner.py [--threads 2] [--epochs N] [override ...]``, e.g.
``python benchmarks/profile_learner.py env=offroad-3ag preset=offroad --name learner_profile_offroad``.
Writes ``benchmarks/results/<name>.json`` (default ``learner_profile``).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time
from collections import defaultdict
from pathlib import Path

import torch
from torch.utils._python_dispatch import TorchDispatchMode

from common import write_results

DEFAULT_OVERRIDES = ["env=vmas/balance", "critic=mlp", "preset=benchmarl"]
MATMULS = {torch.ops.aten.mm.default, torch.ops.aten.addmm.default, torch.ops.aten.bmm.default}


def make_trainer(overrides: list[str], run_dir: Path):
    """A ``Trainer`` composed exactly as ``marl-vlcm train <overrides>`` would compose it."""
    from hydra import compose, initialize_config_module
    from omegaconf import OmegaConf

    from marl_vlcm.cli import PRESETS, _register
    from marl_vlcm.jobs import train

    _register(train)
    with initialize_config_module(PRESETS.removeprefix("pkg://"), version_base="1.3"):
        cfg = compose("train", [*overrides, f"run_dir={run_dir}", "logger.wandb=false", "eval.episodes=0"])
    return train.Trainer(OmegaConf.to_object(cfg))


class MatmulShapes(TorchDispatchMode):
    """Records ``(m, k, n)`` of every matmul dispatched inside the block."""

    def __init__(self) -> None:
        super().__init__()
        self.shapes: list[tuple[int, int, int]] = []

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        if func in MATMULS:
            a, b = (args[1], args[2]) if func is torch.ops.aten.addmm.default else (args[0], args[1])
            batch = a.shape[0] if a.ndim == 3 else 1
            self.shapes += [(a.shape[-2], a.shape[-1], b.shape[-1])] * batch
        return func(*args, **(kwargs or {}))


def matmul_rate(shapes: list[tuple[int, int, int]], repeats: int = 5, min_s: float = 0.3) -> float:
    """Best FLOP/s of running ``torch.mm`` over ``shapes`` back to back (fp32, contiguous inputs)."""
    pairs = [(torch.randn(m, k), torch.randn(k, n)) for m, k, n in shapes]
    flops = sum(2 * m * k * n for m, k, n in shapes)
    for a, b in pairs:
        torch.mm(a, b)
    best = 0.0
    for _ in range(repeats):
        loops, start = 0, time.perf_counter()
        while True:
            for a, b in pairs:
                torch.mm(a, b)
            loops += 1
            elapsed = time.perf_counter() - start
            if elapsed >= min_s:
                break
        best = max(best, loops * flops / elapsed)
    return best


def step_phases(learner, minibatch, clock: dict[str, float], stats: list) -> None:
    """One PPO step as :meth:`Mappo._step` runs it, each phase on its own clock."""
    t0 = time.perf_counter()
    out = learner.loss(minibatch)
    total = sum(out[key] for key in out.keys() if key.startswith("loss_"))
    t1 = time.perf_counter()
    learner.optimizer.zero_grad(set_to_none=True)
    total.backward()
    t2 = time.perf_counter()
    norms = learner.clip_gradients()
    t3 = time.perf_counter()
    learner.optimizer.step()
    t4 = time.perf_counter()
    stats.append(learner.step_metrics(out, norms))
    t5 = time.perf_counter()
    for name, a, b in (("loss_forward", t0, t1), ("backward", t1, t2), ("clip_grad_norm", t2, t3),
                       ("optimizer_step", t3, t4), ("metrics", t4, t5)):
        clock[name] += b - a


def profile_update(learner, batch, generator) -> dict:
    """The update's phases, timed one by one over all its minibatches."""
    clock: dict[str, float] = defaultdict(float)
    stats: list = []
    start = time.perf_counter()
    flat, groups = learner.training_view(batch)
    clock["select_reshape"] += time.perf_counter() - start
    steps = 0
    for _ in range(learner.cfg.epochs):
        t0 = time.perf_counter()
        minibatches = list(learner.minibatches(flat, generator, groups))
        clock["minibatch_slicing"] += time.perf_counter() - t0
        for minibatch in minibatches:
            step_phases(learner, minibatch, clock, stats)
            steps += 1
    t0 = time.perf_counter()
    learner.mean_metrics(stats)
    clock["metrics"] += time.perf_counter() - t0
    return {"steps": steps, "total_s": time.perf_counter() - start, "phases_s": dict(clock)}


class Clocks:
    """Seconds spent inside wrapped callables, by name (a call nested in another counts in both)."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)

    def wrap(self, owner, attribute: str, name: str) -> None:
        """Time ``owner.attribute`` (set on the instance, so only this object's calls are timed)."""
        inner = getattr(owner, attribute)

        def timed(*args, **kwargs):
            start = time.perf_counter()
            try:
                return inner(*args, **kwargs)
            finally:
                self.seconds[name] += time.perf_counter() - start
                self.calls[name] += 1

        setattr(owner, attribute, timed)


def profile_collection(trainer) -> dict:
    """One ``Trainer._collect`` split into the policy (its network; distribution and sampling), the env
    (the base env's step, for VMAS further the simulator's own step; the env's transforms; reset and
    ``step_mdp``), the collector's own work between them, and the copy of the rollout."""
    collector = trainer.collector
    env, actor = collector.env, trainer.actor
    base = getattr(env, "base_env", env)
    clocks = Clocks()
    clocks.wrap(actor, "forward", "policy")
    clocks.wrap(actor.module[0], "forward", "policy_network")
    clocks.wrap(env, "step_and_maybe_reset", "env_step_and_maybe_reset")
    clocks.wrap(env, "_step", "env_step_with_transforms")
    clocks.wrap(base, "_step", "env_base_step")
    simulator = base.__dict__.get("_env") if hasattr(base, "_env") else None
    if simulator is not None and hasattr(simulator, "step"):
        clocks.wrap(simulator, "step", "vmas_simulator_step")
    start = time.perf_counter()
    with trainer_threads(trainer):
        collector.set_seed(trainer.cfg.seed * 1_000_003 + trainer.iteration)
        rollout = collector.rollout()
    rolled = time.perf_counter()
    rollout.clone()
    end = time.perf_counter()
    for owner in (actor, actor.module[0], env, base, simulator):  # back to the class methods
        for attribute in ("forward", "step_and_maybe_reset", "_step", "step"):
            if owner is not None and attribute in vars(owner):
                delattr(owner, attribute)
    t = clocks.seconds
    split = {"policy_network": t["policy_network"],
             "policy_distribution_and_sampling": t["policy"] - t["policy_network"],
             "env_base_step": t["env_base_step"],
             "env_transforms": t["env_step_with_transforms"] - t["env_base_step"],
             "env_reset_and_step_mdp": t["env_step_and_maybe_reset"] - t["env_step_with_transforms"],
             "collector_rest": (rolled - start) - t["policy"] - t["env_step_and_maybe_reset"],
             "rollout_clone": end - rolled}
    if "vmas_simulator_step" in t:
        split["of_env_base_step_vmas_simulator"] = t["vmas_simulator_step"]
        split["of_env_base_step_torchrl_vmas_wrapper"] = t["env_base_step"] - t["vmas_simulator_step"]
    return {"total_s": end - start, "steps": clocks.calls["policy"], "split_s": split,
            "ms_per_step": {k: 1000 * v / max(clocks.calls["policy"], 1) for k, v in split.items()}}


def trainer_threads(trainer):
    from marl_vlcm.jobs.train import torch_threads

    return torch_threads(trainer.cfg.collector.threads)


def loss_forward_split(learner, minibatches: list) -> dict[str, float]:
    """Mean seconds per minibatch of the loss forward's parts, run in isolation with gradient on."""
    actor, critic = learner.actor, learner.critic
    network = actor.module[0]  # the TensorDictModule before the probabilistic head
    parts: dict[str, list[float]] = defaultdict(list)
    for minibatch in minibatches:
        td = minibatch.copy()
        t0 = time.perf_counter()
        network(td)
        t1 = time.perf_counter()
        dist = actor.get_dist(td)
        log_prob = dist.log_prob(td.get(actor.out_keys[0]))
        t2 = time.perf_counter()
        critic(td)
        t3 = time.perf_counter()
        learner.loss(minibatch)
        t4 = time.perf_counter()
        del log_prob
        parts["actor_network"].append(t1 - t0)
        parts["distribution_and_log_prob"].append(t2 - t1)  # get_dist reruns the network: subtracted below
        parts["critic_forward"].append(t3 - t2)
        parts["loss_forward_total"].append(t4 - t3)
    mean = {k: statistics.fmean(v) for k, v in parts.items()}
    mean["distribution_and_log_prob"] -= mean["actor_network"]
    mean["rest_of_loss"] = mean["loss_forward_total"] - (mean["actor_network"] + mean["distribution_and_log_prob"]
                                                         + mean["critic_forward"])
    return mean


def update_flops(learner, minibatch) -> tuple[int, list[tuple[int, int, int]]]:
    """Matmul FLOPs (2 m k n each) of one minibatch's loss forward + backward, and the matmul shapes it ran.
    (``torch.utils.flop_counter.FlopCounterMode`` counts the same ops, but its module hooks trip over the
    tensordicts of parameters that TorchRL's loss swaps into its modules.)"""
    shapes = MatmulShapes()
    with shapes:
        out = learner.loss(minibatch)
        total = sum(out[key] for key in out.keys() if key.startswith("loss_"))
        learner.optimizer.zero_grad(set_to_none=True)
        total.backward()
    learner.optimizer.zero_grad(set_to_none=True)
    return sum(2 * m * k * n for m, k, n in shapes.shapes), shapes.shapes


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("overrides", nargs="*", help=f"train overrides (default: {' '.join(DEFAULT_OVERRIDES)})")
    parser.add_argument("--threads", type=int, default=2, help="torch threads of the update and the peak")
    parser.add_argument("--epochs", type=int, default=None,
                        help="time this many epochs of the update (default: the config's); per-step figures are "
                             "the same, and the update is also given scaled to the config's epochs")
    parser.add_argument("--name", default="learner_profile", help="results file name")
    parser.add_argument("--run-dir", type=Path, default=Path("/tmp/profile_learner"))
    args = parser.parse_args()
    overrides = args.overrides or DEFAULT_OVERRIDES

    trainer = make_trainer([*overrides, f"threads={args.threads}"], args.run_dir)
    learner, cfg = trainer.learner, trainer.cfg
    config_epochs = cfg.algorithm.epochs
    learner.cfg.epochs = args.epochs or config_epochs
    print(f"[profile] warm-up iteration ({cfg.frames_per_batch} frames) ...", flush=True)
    trainer._iteration()

    print("[profile] timed iteration ...", flush=True)
    t0 = time.perf_counter()
    batch = trainer._collect().to(cfg.device)
    t1 = time.perf_counter()
    with torch.no_grad():
        learner.critic.estimate_values(batch)
        t2 = time.perf_counter()
        learner.gae(batch)
    t3 = time.perf_counter()
    generator_state = trainer.generator.get_state()
    update = profile_update(learner, batch, trainer.generator)
    trainer.generator.set_state(generator_state)
    t4 = time.perf_counter()
    learner.update(batch, trainer.generator)  # the same update untimed: the phases' clocks cost little
    update_s = time.perf_counter() - t4
    collection = profile_collection(trainer)
    trainer.collector.shutdown()

    flat, groups = learner.training_view(batch)
    minibatches = list(learner.minibatches(flat, torch.Generator().manual_seed(0), groups))
    split = loss_forward_split(learner, minibatches)
    flops_per_step, shapes = update_flops(learner, minibatches[0])
    update_flops_total = flops_per_step * update["steps"]  # of the epochs timed
    same_shapes_peak = matmul_rate(shapes)
    square_peak = matmul_rate([(1024, 1024, 1024)])
    achieved = update_flops_total / update_s
    per_step_ms = {k: 1000 * v / update["steps"] for k, v in update["phases_s"].items()}
    scale = config_epochs / learner.cfg.epochs  # the config's update from the epochs timed here
    steps_full = update["steps"] * scale
    results = {
        "command": f"python benchmarks/profile_learner.py --threads {args.threads}"
                   f"{f' --epochs {args.epochs}' if args.epochs else ''} --name {args.name} {' '.join(overrides)}",
        "overrides": overrides, "threads": args.threads, "frames_per_batch": cfg.frames_per_batch,
        "minibatch_size": minibatches[0].numel(), "epochs_timed": learner.cfg.epochs,
        "config_epochs": config_epochs, "update_steps_timed": update["steps"], "update_steps_config": steps_full,
        "iteration_s": {"collection": t1 - t0, "critic_values": t2 - t1, "gae": t3 - t2,
                        "update_timed": update_s, "update_phase_timed": update["total_s"],
                        "update_config_epochs": update_s * scale},
        "update_phases_s": update["phases_s"], "update_phases_ms_per_step": per_step_ms,
        "loss_forward_split_ms_per_step": {k: 1000 * v for k, v in split.items()},
        "flops": {"per_step": flops_per_step, "per_update_config_epochs": flops_per_step * steps_full,
                  "matmul_shapes_per_step": [list(s) for s in shapes]},
        "flop_per_s": {"update_achieved": achieved, "same_shapes_matmul_peak": same_shapes_peak,
                       "square_1024_matmul_peak": square_peak,
                       "update_fraction_of_same_shapes_peak": achieved / same_shapes_peak,
                       "update_fraction_of_square_peak": achieved / square_peak,
                       "update_config_epochs_s_at_same_shapes_peak": flops_per_step * steps_full / same_shapes_peak},
        "frames_per_s_this_iteration": cfg.frames_per_batch / (t3 - t0 + update_s * scale),
        "collection_split": collection,
        "load_average_1_5_15_min_at_end": list(os.getloadavg()),
    }
    path = write_results(args.name, results)
    it = results["iteration_s"]
    print(f"\niteration: collection {it['collection']:.2f} s, values {it['critic_values']:.3f} s, "
          f"GAE {it['gae']:.3f} s, update {it['update_timed']:.2f} s for {update['steps']} steps (phase-timed "
          f"{it['update_phase_timed']:.2f} s), {it['update_config_epochs']:.2f} s scaled to {config_epochs} epochs")
    print(f"collection ({collection['steps']} steps, {collection['total_s']:.2f} s), ms per step: "
          + ", ".join(f"{k} {v:.2f}" for k, v in collection["ms_per_step"].items()))
    print("update, ms per step: " + ", ".join(f"{k} {v:.2f}" for k, v in per_step_ms.items()))
    print("loss forward, ms per step: " + ", ".join(f"{k} {1000 * v:.2f}" for k, v in split.items()))
    print(f"FLOPs per step {flops_per_step / 1e6:.0f} M, per update {flops_per_step * steps_full / 1e9:.0f} G; "
          "achieved "
          f"{achieved / 1e9:.1f} GFLOP/s = {achieved / same_shapes_peak:.0%} of the same-shapes matmul peak "
          f"({same_shapes_peak / 1e9:.1f} GFLOP/s; 1024^3: {square_peak / 1e9:.1f} GFLOP/s) at {args.threads} "
          f"threads; at that peak the update would take {flops_per_step * steps_full / same_shapes_peak:.2f} s")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
